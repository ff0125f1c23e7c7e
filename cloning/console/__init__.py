"""The human instructor console: drive the simulated robot from its sensor views (paper II-B).

`console_main` is the ``emu console`` command (also ``python -m cloning.console.server``);
see docs/console.md and `cloning.console.server`. Names are imported on first use, so
importing the package costs nothing and ``-m cloning.console.server`` runs cleanly.
"""

__all__ = ["ConsoleConfig", "ConsoleServer", "console_main", "make_server"]


def __getattr__(name):
    if name in __all__:
        from cloning.console import server

        return getattr(server, name)
    raise AttributeError(f"module 'cloning.console' has no attribute {name!r}")
