"""Script equivalent of ``wajepa study`` (the toy-scale study of WA-JEPA's claims on a synthetic world).

    python scripts/run_study.py --out runs/study            # the full study (about an hour on 2 CPU cores)
    python scripts/run_study.py --quick --out runs/quick    # the same protocol in minutes
"""

from navsim_wajepa.study.main import study_cli

if __name__ == "__main__":
    raise SystemExit(study_cli())
