"""Reference hosts trained from random init: ``lepard``, ``eloftr``, ``matr2d3d``."""
