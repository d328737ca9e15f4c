"""Controllers: pure ``init``/``step`` pairs (see :mod:`ripjax.controllers.base`)."""

from .base import Controller, Observation, no_record
from .feedforward import SIGNALS, open_loop, parse_input_spec

__all__ = ["Controller", "Observation", "no_record", "open_loop", "parse_input_spec", "SIGNALS"]
