"""Built-in filter spec files (installed as the ``cftool.specs`` package data)."""
