"""cliport: language-conditioned pick-and-place policies (CLIPort, CoRL 2021)."""
__version__ = "0.1.0"
