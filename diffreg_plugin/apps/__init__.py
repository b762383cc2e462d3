"""The ``diffreg`` commands ``match`` and ``register``: files in, results out, exit codes.

Each module reads the user's files (:mod:`diffreg_plugin.io`), runs a pipeline
(:mod:`diffreg_plugin.pipelines`) and writes its outputs; the CLI imports it on demand.
"""
