"""Multi-seed NAVSIM scoring (same as ``wajepa score``): sample every seed's trajectories in
batched passes, score each seed with NAVSIM's own evaluator, summarise over seeds.

    python scripts/run_multiseed_pdm_score.py --out DIR train_test_split=navtest \
        metric_cache_path=... agent=wa_jepa_agent agent.checkpoint_path=... experiment_name=...

See docs/scoring.md for the one-stage and two-stage commands.
"""

from __future__ import annotations

import sys

from navsim_wajepa.scoring.cli import score_cli

if __name__ == "__main__":
    sys.exit(score_cli(sys.argv[1:]))
