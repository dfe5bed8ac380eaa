"""The errors of ``wajepa score`` and its check that the real devkit is installed."""

from __future__ import annotations

from .. import devkit

INSTALL_HINT = (
    "wajepa score needs the real NAVSIM devkit (github.com/autonomousvision/navsim, commit 359c7f7 or later, or "
    "branch v1.1 for v1 PDMS) and nuplan-devkit (tag nuplan-devkit-v1.2), both installed from source with "
    "`pip install -e`; neither is on PyPI, and the PyPI package named 'navsim' is an unrelated project. See the "
    "README section 'Install' and docs/scoring.md. (If they are installed, check that "
    "NAVSIM_WAJEPA_FORCE_STANDINS is not set and that `python -c \"import navsim.agents.abstract_agent\"` works.)"
)


class DevkitMissingError(RuntimeError):
    """The NAVSIM / nuPlan devkits are not importable; the message says how to install them."""


class ScoringError(RuntimeError):
    """A multi-seed scoring step failed; the message names the seed, file or setting."""


def require_devkit() -> None:
    if not devkit.HAVE_NAVSIM:
        raise DevkitMissingError(INSTALL_HINT)
