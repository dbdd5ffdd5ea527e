"""hermpdqn: HER-MPDQN for parameterized-action UAV navigation, as a TorchRL pipeline."""

from __future__ import annotations

__version__ = "0.1.0"
