"""Hydra search-path plugin: makes ``agent=wa_jepa_agent`` (and its variants) resolvable in
every Hydra app of the environment, NAVSIM's ``run_training.py`` and ``run_pdm_score*.py``
included, with no extra command-line flags.

Hydra discovers plugins in the ``hydra_plugins`` namespace package (no ``__init__.py`` at that
level); this one appends ``pkg://navsim_wajepa.agent_configs`` after the app's own config
roots, so NAVSIM's own groups keep precedence.
"""

from hydra.core.config_search_path import ConfigSearchPath
from hydra.plugins.search_path_plugin import SearchPathPlugin

# A light import (argparse only), made by every Hydra app that discovers this plugin.
from navsim_wajepa.searchpath import WAJEPA_CONFIGS as WAJEPA_CONFIG_PATH


class WAJEPASearchPathPlugin(SearchPathPlugin):
    def manipulate_search_path(self, search_path: ConfigSearchPath) -> None:
        search_path.append(provider="navsim-wajepa", path=WAJEPA_CONFIG_PATH)
