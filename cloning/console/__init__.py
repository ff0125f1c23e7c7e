"""The human instructor console: drive the simulated robot from its sensor views (paper II-B).

`console_main` is the ``emu console`` command; see docs/console.md and `server`.
"""

from cloning.console.server import ConsoleConfig, ConsoleServer, console_main, make_server

__all__ = ["ConsoleConfig", "ConsoleServer", "console_main", "make_server"]
