"""The ``stereorisk`` command line (typer). Installed as ``stereorisk.cli``."""
