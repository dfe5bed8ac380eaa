"""``wajepa navsim-searchpath``: the explicit ``hydra.searchpath`` override, a fallback for
environments where Hydra plugin discovery is disabled. The override replaces the primary
config's list, so NAVSIM's own entry is listed again."""

from __future__ import annotations

import argparse
from typing import List, Optional

NAVSIM_COMMON = "pkg://navsim.planning.script.config.common"
WAJEPA_CONFIGS = "pkg://navsim_wajepa.agent_configs"


def searchpath_override() -> str:
    return f"'hydra.searchpath=[{NAVSIM_COMMON},{WAJEPA_CONFIGS}]'"


def searchpath_cli(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(
        prog="wajepa navsim-searchpath",
        description="Print the hydra.searchpath override that makes agent=wa_jepa_agent resolvable in NAVSIM's "
                    "scripts (only needed if the hydra_plugins search-path plugin is not discovered).",
    )
    parser.parse_args(argv)
    print(searchpath_override())
    return 0
