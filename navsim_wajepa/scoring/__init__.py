"""``wajepa score``: 10-seed NAVSIM scoring through NAVSIM's own evaluator.

The paper scores its stochastic flow sampler with a fixed set of seeds, each seed a full and
independent NAVSIM evaluation. This module does that in three steps, never re-implementing
PDMS / EPDMS:

1. **Trajectories.** NAVSIM's ``SceneLoader`` gives the split's tokens (``tokens_stage_one``; for
   two-stage splits also ``reactive_tokens_stage_two`` from the synthetic scenes). Every scene is
   encoded once and all seeds are sampled in one batched pass
   (``agent.sample_trajectories(features, seeds) -> [B, S, 8, 3]``: seed k gives the
   same trajectory alone or in a batch). Each seed's trajectories are stored as a NAVSIM
   submission pickle ``<out>/seed_<k>/submission.pkl`` with exactly the structure of
   ``run_create_submission_pickle.py``.
2. **Scoring.** For each seed, NAVSIM's own scoring main runs in a subprocess
   (``run_pdm_score_one_stage.py`` for one-stage splits such as navtest, ``run_pdm_score.py`` for
   navhard_two_stage / warmup_two_stage), with the user's NAVSIM overrides and
   ``agent=`` replaced by :class:`PrecomputedTrajectoryAgent`, which serves the seed's stored
   trajectory for ``scene.scene_metadata.initial_token`` (``requires_scene=True`` is what makes
   NAVSIM hand it the scene). NAVSIM therefore does everything else: token selection (scene tokens
   intersected with the metric cache), traffic policies, PDM simulation and scoring, the human
   penalty filter, the extended-comfort aggregation and the two-stage weighting, and it writes its
   CSV to ``<out>/seed_<k>/<timestamp>.csv`` (hydra files under ``seed_<k>/code/hydra``).
   ``run_pdm_score_from_submission.py`` is not used: at 359c7f7 it only implements the two-stage
   aggregation (it reads ``train_test_split.reactive_all_mapping``, which one-stage splits lack) and
   it scores stage one with reactive traffic, unlike ``run_pdm_score_one_stage.py``.
3. **Aggregate.** A sidecar ``<csv>.meta.json`` (split, human_penalty_filter, epdms_variant, seed,
   navsim_commit, ...) is written next to each CSV and ``scoring.score_csv.summarize_score_csvs`` writes
   ``<out>/summary.md`` and ``<out>/summary.json``.

Resumable: a seed whose CSV exists is not scored again; a seed whose ``submission.pkl`` exists is
not sampled again; an interrupted sampling pass resumes from ``<out>/trajectories.partial.pkl``.

NAVSIM types come only through ``navsim_wajepa.devkit``; NAVSIM's scripts are run as
subprocesses (``python -m <module>``) and its hydra configs are composed by name, so nothing here
imports ``navsim`` itself.

The package, one concern per module (each imports only those above it):

- ``errors``: the two errors of scoring and the devkit check;
- ``plan``: the output folder's layout, what is left to do per seed, and the summary;
- ``submission``: NAVSIM's submission pickle (build, validate, read, write);
- ``replay``: ``PrecomputedTrajectoryAgent``, the NAVSIM agent that serves a seed's trajectories;
- ``navsim_runner``: NAVSIM's configs, overrides and scoring mains (subprocesses), metric caches;
- ``identity``: what determines a folder's results, so that a changed run is never mixed in;
- ``sampling``: all seeds sampled in batched passes over the split's scenes;
- ``cli``: ``wajepa score`` (typed ``ScoreOptions``; the library functions never see argparse).
"""
