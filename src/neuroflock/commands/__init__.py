"""Top layer: the command-line interface (``neuroflock`` and its sub-commands)."""
