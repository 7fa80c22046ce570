"""Optional dependencies: what a command needs beyond the core install, and the error if absent.

scipy, matplotlib and psutil serve only some commands, so they are extras of the ``dve``
distribution (pyproject's ``[project.optional-dependencies]``), not core dependencies. The
modules that need one import it through :func:`require`, so a missing extra surfaces as one
:class:`MissingExtraError` that the CLI prints as a single line naming the extra to install.
"""

from __future__ import annotations

import importlib
from types import ModuleType


class MissingExtraError(ImportError):
    """A module from an extra that is not installed; ``extra`` names the one to install."""

    def __init__(self, module: str, extra: str) -> None:
        super().__init__(f"this command needs the [{extra}] extra: pip install 'dve[{extra}]'",
                         name=module)
        self.extra = extra


def require(module: str, extra: str) -> ModuleType:
    """``module`` imported, or :class:`MissingExtraError` naming ``extra`` when it is absent.

    Only the absence of ``module`` itself (or of its top-level package) is translated: an
    installed package that fails on its own missing dependency keeps its original error.
    """
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name is None or not (module == exc.name or module.startswith(exc.name + ".")):
            raise
        raise MissingExtraError(module, extra) from exc
