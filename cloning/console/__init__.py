"""The human instructor console: drive the simulated robot from its sensor views (paper II-B).

`cloning.console.session` is a run: its rules and its recording (traces in train/,
failed/, evaluation/, partial/); `cloning.console.server` is the HTTP side (request
checks, static page, JSON API); `cloning.console.imaging` makes the pictures (false-colour
PNG data URLs); `cloning.console.commands` is the ``emu console`` command (also
``python -m cloning.console.commands``); see docs/console.md. Names are imported on
first use, so importing the package costs nothing.
"""

_HOMES = {"ConsoleConfig": "session", "HumanInstructor": "session", "ConsoleServer": "server", "make_server": "server",
          "add_console_arguments": "commands", "run_console": "commands"}

__all__ = sorted(_HOMES)


def __getattr__(name):
    if name in _HOMES:
        import importlib

        return getattr(importlib.import_module(f"cloning.console.{_HOMES[name]}"), name)
    raise AttributeError(f"module 'cloning.console' has no attribute {name!r}")
