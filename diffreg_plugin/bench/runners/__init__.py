"""One benchmark per module (``diffreg bench TASK`` and friends) and ``train_demo_weights``."""
