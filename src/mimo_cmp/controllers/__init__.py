"""Controllers behind one contract (see :mod:`mimo_cmp.controllers.base`)."""

from mimo_cmp.controllers.base import Controller, OpenLoop, StepInfo

__all__ = ["Controller", "OpenLoop", "StepInfo"]
