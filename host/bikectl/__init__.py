"""bikectl: host tools for the critic neuro-fuzzy bicycle controller (library API; the CLI is bikectl.cli)."""

__version__ = "0.1.0"
