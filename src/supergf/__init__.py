"""SuperGF: one local-feature pass gives both matching features and a global descriptor."""

__version__ = "0.1.0"
