"""``wajepa closed-loop run|serve``: closed loop on the synthetic world, HUGSIM's protocol and scores.

``run`` drives every planner through every episode of a world split (``world_sim.split_episodes``) and
writes, under ``--out``:

- ``scenarios/synthetic/<scene>-easy-00.yaml``: the episodes, as HUGSIM's scenario YAMLs;
- ``results/synthetic_<planner>/<scene>_easy_00/``: per episode HUGSIM's ``eval.json`` (when scored),
  ``episode.json`` (how it ended), ``output.txt`` (the client's log);
- ``closed_loop.md`` and ``closed_loop.json``: HD-Score and its sub-metrics per planner, overall and per
  situation tag, with 95% t-intervals over training seeds, and ``wajepa hugsim-stats``' tables;
- ``pictures/<planner>/<episode>.gif``: the front camera beside a bird's-eye view, for the first episode of
  each ``--pictures`` tag (drawn when the episode runs).

Planners: ``expert`` (the log's own future, through the controller: the reference), ``cv`` (NAVSIM's
constant velocity: the current speed, straight ahead), and a study folder's (``--study``) ego-status MLP
cells (``mlp.pt``, through the HUGSIM client's conversion of ``(obs, info)`` to NAVSIM's ``AgentInput``),
all in the simulator's process; every WA-JEPA checkpoint of the study, and any NAVSIM agent config
(``agent:NAME[@CHECKPOINT]``), each driven by the real ``scripts/hugsim_client.sh`` launched per episode as
HUGSIM launches it. ``--jobs N`` runs N episodes at a time, each in its own worker process. A rerun resumes: an episode with its ``episode.json`` is not
run again. A client that crashes costs its episode, which is recorded as failed (no ``eval.json``) and
counts as 0 in the tables (HUGSIM's ``--missing zero``), never silently dropped.

``serve`` runs the simulator of one episode for a client started by someone else (or by ``--client``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from ..fileio import atomic_write_text, check_output_dir
from .world_sim import HUGSIM_SIZE, PLAN_DT, EpisodeSpec, WorldSim, WorldSimError, log_world, split_episodes

REPO = Path(__file__).resolve().parents[2]
CLIENT_SCRIPT = REPO / "scripts" / "hugsim_client.sh"
DATASET = "synthetic"
METRICS = ("hdscore", "pdms", "nc", "dac", "ttc", "c", "rc")


@dataclass(frozen=True)
class PlannerSpec:
    """One planner of a closed-loop run: ``key`` groups its training seeds (the intervals are over them)."""

    key: str
    seed: Optional[int] = None
    kind: str = "client"  # expert | cv | mlp (a study's MLP cell, in-process) | client (WA-JEPA, launched)
    checkpoint: Optional[str] = None
    overrides: Tuple[str, ...] = ()
    agent_config: str = "wa_jepa_agent_tiny"
    config_dir: Optional[str] = None  # a hydra config folder with the agent config (the client's --config-dir)

    @property
    def label(self) -> str:
        return self.key if self.seed is None else f"{self.key}-seed{self.seed}"


def cv_planner(obs: Dict[str, Any], info: Dict[str, Any]) -> np.ndarray:
    """NAVSIM's constant velocity: ``pose_i = ((i + 1) 0.5 s |v|, 0)``, as HUGSIM's (right, forward)."""
    forward = float(info["ego_velo"]) * PLAN_DT * np.arange(1, 9)
    return np.stack([np.zeros(8), forward], axis=1)


class StudyMLPAgent:
    """A study's ego-status MLP cell (``mlp.pt``) as a NAVSIM agent: ``compute_trajectory`` from the ego
    status (and the history poses, for ``status+history``), the features the study trained it on."""

    def __init__(self, path: Path):
        import torch

        from ..eval.baselines import EgoStatusMLP

        try:
            payload = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as error:  # noqa: BLE001 - named, whatever torch raises on a bad file
            raise WorldSimError(f"MLP weights {path}: could not be read ({type(error).__name__}: {error})") from None
        missing = {"state_dict", "inputs", "hidden", "state_dim", "num_poses"} - set(payload if isinstance(payload, dict) else ())
        if missing or payload["inputs"] not in ("status", "status+history"):
            raise WorldSimError(f"MLP weights {path}: not a study MLP cell's mlp.pt (missing {sorted(missing)} or "
                                f"inputs {payload.get('inputs') if isinstance(payload, dict) else None!r})")
        self.inputs = payload["inputs"]
        self.mlp = EgoStatusMLP(hidden=payload["hidden"], num_poses=payload["num_poses"], state_dim=payload["state_dim"])
        self.mlp.load_state_dict(payload["state_dict"])
        self.mlp.eval()

    def compute_trajectory(self, agent_input):
        import torch

        from ..agent.features import ego_state_vector, history_poses

        x = ego_state_vector(agent_input.ego_statuses[-1])
        if self.inputs == "status+history":
            x = np.concatenate([x, history_poses(agent_input, len(agent_input.ego_statuses)).reshape(-1)])
        with torch.no_grad():
            poses = self.mlp(torch.from_numpy(x.astype(np.float32))[None])[0].double().numpy()
        return _Trajectory(poses)


@dataclass
class _Trajectory:
    poses: np.ndarray


def mlp_planner(path: Path):
    """An in-process planner of a study MLP cell, through the HUGSIM client's conversion (``HugsimPlanner``)."""
    from .hugsim import HugsimPlanner

    return HugsimPlanner(StudyMLPAgent(path)).step


def study_planners(study: Path) -> Tuple[Path, str, List[PlannerSpec]]:
    """The world, held-out split and WA-JEPA checkpoints of a ``wajepa study`` folder: every cell of a
    WA-JEPA variant with a Stage-2 checkpoint, with the client overrides that rebuild its agent."""
    from ..study.protocol import planner as study_planner
    from ..study.run import TEST_SPLIT

    results = study / "results.json"
    if not results.is_file():
        raise WorldSimError(f"--study {study}: no results.json (expected a finished `wajepa study` folder)")
    settings = json.loads(results.read_text())["settings"]
    agent = settings["agent"]
    base = [f"config.image_size=[{settings['image_size'][0]},{settings['image_size'][1]}]"]
    for key in ("encoder_arch", "predictor_width", "predictor_depth", "predictor_heads"):
        if key in agent:
            base.append(f"config.{key}={agent[key]}")
    base += [f"+config.encoder_overrides.{k}={v}" for k, v in (agent.get("encoder_overrides") or {}).items()]
    from ..study.cells import StudyStateError
    from ..study.protocol import PLANNER_KEYS, recipe_pins
    from ..study.run import MLP_WEIGHTS, final_checkpoint

    specs = []
    for key in [k for k in PLANNER_KEYS if (study / "runs" / k).is_dir()]:
        p = study_planner(key)
        if p.kind == "mlp":
            for seed_dir in sorted((study / "runs" / key).glob("seed_*")):
                if (seed_dir / MLP_WEIGHTS).is_file():
                    specs.append(PlannerSpec(key, int(seed_dir.name.split("_")[1]), "mlp", str(seed_dir / MLP_WEIGHTS)))
            continue
        if p.kind != "wajepa":
            continue
        switches = [f"config.{k}={json.dumps(v) if isinstance(v, bool) else v}"
                    for k, v in {**recipe_pins(p.agent), **p.agent}.items()]  # the planner, not the tiny preset
        for seed_dir in sorted((study / "runs" / key).glob("seed_*")):
            if not any((seed_dir / "checkpoints").glob("*.ckpt")):
                continue  # a cell that has not trained yet
            try:
                checkpoint = final_checkpoint(seed_dir, settings["stage2_steps"])
            except StudyStateError as error:
                raise WorldSimError(f"--study {study}: {error}") from None
            specs.append(PlannerSpec(key, int(seed_dir.name.split("_")[1]), "client", str(checkpoint),
                                     tuple(base + switches)))
    return study / "world", TEST_SPLIT, specs


def scenario_yaml(spec: EpisodeSpec) -> str:
    """HUGSIM's scenario YAML of an episode (the keys ``wajepa hugsim-stats`` reads, and where it comes from)."""
    return (f"scene_name: {spec.scene_name}\nmode: {spec.mode}\nlog_name: {spec.log_name}\nsplit: {spec.split}\n"
            f"start_frame: {spec.start_frame}\nframes: {spec.frames}\ntag: {spec.tag}\ntags: [{', '.join(spec.tags)}]\n")


class Worlds:
    """The log worlds and renderers of a run, built once per log."""

    def __init__(self, root: Path):
        self.root, self._worlds, self._renderers = Path(root), {}, {}

    def sim(self, spec: EpisodeSpec, reactive: bool, image_size) -> WorldSim:
        from .world_sim import make_renderer

        if spec.log_name not in self._worlds:
            self._worlds = {spec.log_name: log_world(self.root, spec.split, spec.log_name)}  # one log at a time
            self._renderers = {spec.log_name: make_renderer(self.root, self._worlds[spec.log_name])}
        return WorldSim(self.root, spec, world=self._worlds[spec.log_name], renderer=self._renderers[spec.log_name],
                        reactive=reactive, image_size=image_size)


def client_env(spec: PlannerSpec, threads: int) -> Dict[str, str]:
    """The environment ``scripts/hugsim_client.sh`` reads, for ``spec``'s agent: every ``WAJEPA_*`` variable
    of ours is dropped (the script's settings are the spec's alone, never the caller's shell's)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("WAJEPA_")}
    env.update(WAJEPA_AGENT_CONFIG=spec.agent_config, WAJEPA_PYTHON=sys.executable, WAJEPA_OVERRIDES=" ".join(spec.overrides),
               WAJEPA_DEVICE="cpu", OMP_NUM_THREADS=str(threads),
               PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    if spec.checkpoint is not None:
        env["WAJEPA_CHECKPOINT"] = str(spec.checkpoint)
    if spec.config_dir is not None:
        env["WAJEPA_CONFIG_DIR"] = str(spec.config_dir)
    return env


def agent_planner(text: str, config_dir: Optional[Path]) -> PlannerSpec:
    """``agent:NAME`` or ``agent:NAME@CHECKPOINT``: any NAVSIM agent config, launched as a HUGSIM client
    (``scripts/hugsim_client.sh``; the config is found as the client finds it: ``config_dir``, this
    package's, NAVSIM's)."""
    body = text[len("agent:"):]
    name, _, checkpoint = body.partition("@")
    if not name or "/" in name or (_ and not checkpoint):
        raise WorldSimError(f"--planners {text!r}: expected agent:NAME or agent:NAME@CHECKPOINT (NAME an agent config, "
                            "e.g. agent:constant_velocity_agent)")
    if checkpoint and not Path(checkpoint).is_file():
        raise WorldSimError(f"--planners {text!r}: no checkpoint file {checkpoint}")
    if config_dir is not None and not (Path(config_dir) / "agent" / f"{name}.yaml").is_file():
        raise WorldSimError(f"--config-dir {config_dir}: no agent/{name}.yaml for --planners {text!r}")
    return PlannerSpec(f"agent-{name}", kind="client", checkpoint=str(Path(checkpoint).resolve()) if checkpoint else None,
                       agent_config=name, config_dir=None if config_dir is None else str(Path(config_dir).resolve()))


def episode_done(folder: Path) -> bool:
    """Whether an episode was run to its end: its ``episode.json`` is there (and its ``eval.json`` when
    it was scored); anything else is run again."""
    record = folder / "episode.json"
    if not record.is_file():
        return False
    try:
        status = json.loads(record.read_text()).get("status")
    except (OSError, ValueError):
        return False
    return status == "failed" or (status == "scored" and (folder / "eval.json").is_file())


def first_seeds(planners: Sequence[PlannerSpec]) -> List[PlannerSpec]:
    """Each planner's first training seed only (``--quick``: a smoke run needs every planner, not every seed)."""
    kept: Dict[str, PlannerSpec] = {}
    for p in planners:
        kept.setdefault(p.key, p)
    return list(kept.values())


def picture_episodes(planners: Sequence[PlannerSpec], episodes: Sequence[EpisodeSpec], tags: Sequence[str]):
    """(planner label, episode name) of the GIFs to draw: the first episode of each of ``tags``, for every
    planner's first training seed."""
    chosen = [next(e for e in episodes if e.tag == tag) for tag in tags if any(e.tag == tag for e in episodes)]
    return {(p.label, e.name) for p in first_seeds(planners) for e in chosen}


def run_closed_loop(out: Path, root: Path, split: str, planners: Sequence[PlannerSpec], episodes: Sequence[EpisodeSpec],
                    reactive: bool = False, image_size=HUGSIM_SIZE, progress: bool = True, threads: int = 1,
                    timeout: float = 100.0, picture_tags: Sequence[str] = (), jobs: int = 1) -> Dict[str, Any]:
    """Every planner through every episode (resuming), then the tables; returns the summary. The first
    episode of each of ``picture_tags`` gets a GIF per planner (``pictures/<planner>/<episode>.gif``).
    ``jobs`` episodes run at a time, each in a worker process with its own simulator (and its own client):
    an episode is a simulator and a client taking turns, so one episode keeps about one core busy."""
    if jobs < 1:
        raise ValueError(f"jobs must be positive, got {jobs}")
    out = Path(out)
    scenarios = out / "scenarios" / DATASET
    scenarios.mkdir(parents=True, exist_ok=True)
    for spec in episodes:
        atomic_write_text(scenarios / f"{spec.scene_name}-easy-00.yaml", scenario_yaml(spec))
    todo = [(p, e) for e in episodes for p in planners
            if not episode_done(out / "results" / f"{DATASET}_{p.label}" / e.name)]
    bar = _progress(len(planners) * len(episodes), len(planners) * len(episodes) - len(todo), progress)
    started = time.time()
    pictures = picture_episodes(planners, episodes, picture_tags)
    tasks = [_EpisodeTask(out, Path(root), p, e, reactive, image_size, threads, timeout, (p.label, e.name) in pictures)
             for p, e in todo]
    try:
        if jobs == 1 or len(tasks) <= 1:
            worlds = Worlds(root)
            for task in tasks:
                task.run(worlds)
                if bar is not None:
                    bar.update(1)
        else:
            _run_parallel(tasks, jobs, bar)
    finally:
        if bar is not None:
            bar.close()
    summary = summarize(out, planners, episodes)
    summary["wall_s"] = {"this_run": round(time.time() - started, 1), "episodes_run": len(todo), "jobs": jobs}
    summary["reactive"] = bool(reactive)
    atomic_write_text(out / "closed_loop.json", json.dumps(summary, indent=1) + "\n")
    atomic_write_text(out / "closed_loop.md", format_summary(summary, out))
    return summary


@dataclass(frozen=True)
class _EpisodeTask:
    """One planner through one episode: what a worker process needs to run it (all picklable)."""

    out: Path
    root: Path
    planner: PlannerSpec
    episode: EpisodeSpec
    reactive: bool
    image_size: Any
    threads: int
    timeout: float
    picture: bool

    def run(self, worlds: Worlds) -> None:
        from .pictures import episode_gif
        from .serve import expert_planner, run_episode

        p, e = self.planner, self.episode
        folder = self.out / "results" / f"{DATASET}_{p.label}" / e.name
        # a launched client gets HUGSIM's 450 x 800 cameras; the in-process planners do not look at them
        sim = worlds.sim(e, self.reactive, self.image_size if p.kind == "client" else None)
        sim.record_front = self.picture
        if p.kind == "expert":
            run_episode(sim, folder, planner=expert_planner(sim))
        elif p.kind == "cv":
            run_episode(sim, folder, planner=cv_planner)
        elif p.kind == "mlp":
            run_episode(sim, folder, planner=mlp_planner(Path(p.checkpoint)))
        else:
            run_episode(sim, folder, client_argv=["sh", str(CLIENT_SCRIPT)], env=client_env(p, self.threads),
                        timeout=self.timeout)
        if sim.record_front and sim.frames:
            episode_gif(sim, sim.front_images, self.out / "pictures" / p.label / f"{e.name}.gif")


_WORKER_WORLDS: Dict[str, Worlds] = {}


def _worker_run(task: _EpisodeTask) -> None:
    """A worker's episode; its log worlds are built once per worker and log."""
    import torch

    torch.set_num_threads(task.threads)
    worlds = _WORKER_WORLDS.setdefault(str(task.root), Worlds(task.root))
    task.run(worlds)


def _run_parallel(tasks: Sequence[_EpisodeTask], jobs: int, bar) -> None:
    """The tasks in ``jobs`` spawned worker processes (in order, so that neighbours share a log). An
    error in one stops the run after the episodes in flight; every finished episode is on disk already,
    so a rerun resumes."""
    import multiprocessing
    from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait

    with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(_worker_run, task) for task in tasks]
        pending = set(futures)
        try:
            while pending:
                done, pending = wait(pending, return_when=FIRST_EXCEPTION)
                for future in done:
                    future.result()  # re-raises a worker's error here
                    if bar is not None:
                        bar.update(1)
        except BaseException:
            for future in pending:
                future.cancel()
            raise


def _progress(total: int, done: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=done, desc="closed-loop episodes", unit="episode")


def read_episode(folder: Path) -> Dict[str, Any]:
    record = json.loads((folder / "episode.json").read_text())
    if record.get("status") == "scored":
        scores = json.loads((folder / "eval.json").read_text())
        record["scores"] = {k: float(scores[k]) for k in METRICS}
    else:
        record["scores"] = {k: 0.0 for k in METRICS}  # HUGSIM's --missing zero: a failed episode scores 0
    return record


def summarize(out: Path, planners: Sequence[PlannerSpec], episodes: Sequence[EpisodeSpec]) -> Dict[str, Any]:
    """Per planner run (label): the episode means, per tag and overall, failures and red-light
    violations; per planner (key): statistics over its training seeds."""
    from ..eval.stats import seed_statistics

    tags = sorted({e.tag for e in episodes})
    runs: Dict[str, Any] = {}
    for p in planners:
        records = [read_episode(out / "results" / f"{DATASET}_{p.label}" / e.name) for e in episodes]
        groups = {"all": records, **{t: [r for r, e in zip(records, episodes) if e.tag == t] for t in tags}}
        runs[p.label] = {
            "key": p.key, "seed": p.seed,
            "groups": {g: {"n": len(rs), **{m: float(np.mean([r["scores"][m] for r in rs])) for m in METRICS}}
                       for g, rs in groups.items() if rs},
            "failed": [r["episode"] for r in records if r["status"] == "failed"],
            "collisions": sum(bool(r.get("collision")) for r in records),
            "red_light_violations": sum(int(r.get("red_light_violations", 0)) for r in records),
            "ends": _count(r.get("end", "") for r in records),
        }
    keys: Dict[str, Any] = {}
    for key in dict.fromkeys(p.key for p in planners):
        labels = [p.label for p in planners if p.key == key]
        keys[key] = {"runs": labels, "groups": {}}
        for group in runs[labels[0]]["groups"]:
            values = [runs[label]["groups"][group]["hdscore"] for label in labels]
            stats = seed_statistics(values) if len(values) > 1 else None
            keys[key]["groups"][group] = {"mean": float(np.mean(values)), "n_seeds": len(values),
                                          "ci95": None if stats is None else [stats.ci95_low, stats.ci95_high]}
    return {"episodes": len(episodes), "tags": {t: sum(e.tag == t for e in episodes) for t in tags}, "runs": runs,
            "planners": keys}


def _count(values) -> Dict[str, int]:
    out: Dict[str, int] = {}
    for v in values:
        out[v] = out.get(v, 0) + 1
    return out


def format_summary(summary: Dict[str, Any], out: Path) -> str:
    """``closed_loop.md``: the planners' HD-Score per tag with intervals, the runs' sub-metrics, and
    ``wajepa hugsim-stats``' tables per run."""
    from .hugsim_stats import aggregate, format_tables, read_episodes

    tags = list(summary["tags"])
    lines = [f"# Closed loop on the synthetic world ({summary['episodes']} episodes, "
             f"{'reactive' if summary.get('reactive') else 'log-replay'} agents)", "",
             "HD-Score per planner, mean over training seeds [95% t-interval over training seeds]; "
             "a failed episode counts as 0.", "",
             "| planner | all | " + " | ".join(f"{t} (n={summary['tags'][t]})" for t in tags) + " |",
             "|---|" + "---|" * (len(tags) + 1)]
    for key, entry in summary["planners"].items():
        cells = []
        for group in ["all"] + tags:
            g = entry["groups"].get(group)
            if g is None:
                cells.append("-")
            elif g["ci95"] is None or not all(math.isfinite(v) for v in g["ci95"]):
                cells.append(f"{g['mean']:.3f}")
            else:
                cells.append(f"{g['mean']:.3f} [{g['ci95'][0]:.3f}, {g['ci95'][1]:.3f}]")
        lines.append(f"| {key} ({len(entry['runs'])} run{'s' if len(entry['runs']) > 1 else ''}) | " + " | ".join(cells) + " |")
    lines += ["", "Per run, all episodes:", "",
              "| run | HD-Score | PDMS | NC | DAC | TTC | COM | RC | collisions | red-light violations | failed | ends |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for label, run in summary["runs"].items():
        g = run["groups"]["all"]
        ends = ", ".join(f"{k} {v}" for k, v in sorted(run["ends"].items()))
        lines.append(f"| {label} | " + " | ".join(f"{g[m]:.3f}" for m in METRICS) +
                     f" | {run['collisions']} | {run['red_light_violations']} | {len(run['failed'])} | {ends} |")
    for label in summary["runs"]:
        episodes = read_episodes(out / "results", out / "scenarios", agent=label)
        lines += ["", f"`wajepa hugsim-stats {out / 'results'} --scenarios {out / 'scenarios'} --missing zero --agent {label}`:", "",
                  format_tables(aggregate(episodes, "zero")).rstrip()]
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------- the commands


def _planners(text: str, study: Optional[Path],
              config_dir: Optional[Path] = None) -> Tuple[Optional[Path], Optional[str], List[PlannerSpec]]:
    root = split = None
    specs: List[PlannerSpec] = []
    for name in [n for n in text.split(",") if n]:
        if name == "expert":
            specs.append(PlannerSpec("expert", kind="expert"))
        elif name == "cv":
            specs.append(PlannerSpec("cv", kind="cv"))
        elif name == "study":
            if study is None:
                raise WorldSimError("--planners study needs --study DIR (a `wajepa study` folder)")
            root, split, trained = study_planners(study)
            if not trained:
                raise WorldSimError(f"--study {study}: no WA-JEPA cell with a Stage-2 checkpoint")
            specs += trained
        elif name.startswith("agent:"):
            specs.append(agent_planner(name, config_dir))
        else:
            raise WorldSimError(f"--planners: unknown planner {name!r}; choose from expert, cv, study, agent:NAME")
    if not specs:
        raise WorldSimError("--planners: name at least one planner")
    return root, split, specs


def run_cli(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="wajepa closed-loop run", description=__doc__.split("\n\n")[0])
    parser.add_argument("--world", type=Path, default=None, help="a `wajepa make-world` folder (default: the study's)")
    parser.add_argument("--split", default=None, help="its held-out split (default: the study's, study_test)")
    parser.add_argument("--study", type=Path, default=None, help="a `wajepa study` folder: its WA-JEPA checkpoints")
    parser.add_argument("--planners", default="expert,cv,study",
                        help="comma-separated: expert, cv, study (default all), and agent:NAME[@CHECKPOINT] for any NAVSIM "
                             "agent config launched as a HUGSIM client (e.g. agent:constant_velocity_agent)")
    parser.add_argument("--config-dir", type=Path, default=None,
                        help="a hydra config folder with an agent/ group, for the agent:NAME planners")
    parser.add_argument("--out", type=Path, default=Path("wajepa_closed_loop"))
    parser.add_argument("--reactive", action="store_true", help="vehicles react to the ego (IDM); default: log replay")
    parser.add_argument("--window-s", type=float, default=10.0, help="episode length in seconds (default 10)")
    parser.add_argument("--episodes", type=int, default=None, help="at most this many episodes (spread over the split)")
    parser.add_argument("--quick", action="store_true",
                        help="a smoke run: 2 episodes, and only the first training seed of each planner")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of a client (default 1)")
    parser.add_argument("--jobs", type=int, default=1,
                        help="episodes run at a time, each with its own simulator and client (default 1; 2 on 2 cores "
                             "halves the wall time: an episode's simulator and client take turns on one core)")
    parser.add_argument("--pictures", default="red_light,obstacle,pedestrian,lead_vehicle", metavar="TAGS",
                        help="a GIF of the first episode of each of these tags, per planner ('' for none)")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    try:
        check_output_dir(args.out, [p for p in (args.world, args.study, args.config_dir) if p is not None])
        planner_text = args.planners if args.study is not None or "study" not in args.planners.split(",") else \
            ",".join(n for n in args.planners.split(",") if n != "study")
        study_root, study_split, planners = _planners(planner_text, args.study, args.config_dir)
        root = args.world or study_root
        split = args.split or study_split
        if root is None or split is None:
            raise WorldSimError("give --world and --split, or --study (a `wajepa study` folder)")
        if args.jobs < 1 or args.threads < 1:
            raise WorldSimError(f"--jobs and --threads must be positive, got {args.jobs} and {args.threads}")
        episodes = split_episodes(root, split, args.window_s)
        if args.quick:
            planners = first_seeds(planners)
        limit = 2 if args.quick else args.episodes
        if limit is not None:
            if limit < 1:
                raise WorldSimError(f"--episodes must be positive, got {limit}")
            picks = sorted({int(i) for i in np.linspace(0, len(episodes) - 1, min(limit, len(episodes))).round()})
            episodes = [episodes[i] for i in picks]
    except (WorldSimError, OSError, ValueError) as error:
        print(f"wajepa closed-loop run: error: {error}", file=sys.stderr)
        return 2
    summary = run_closed_loop(args.out, root, split, planners, episodes, reactive=args.reactive,
                              progress=not args.no_progress, threads=args.threads, jobs=args.jobs,
                              picture_tags=[t for t in args.pictures.split(",") if t])
    print((args.out / "closed_loop.md").read_text())
    print(f"closed_loop.md, closed_loop.json and the episodes are in {args.out.resolve()} "
          f"({summary['wall_s']['this_run']} s for {summary['wall_s']['episodes_run']} episodes)")
    return 0


def serve_cli(argv: Optional[List[str]] = None) -> int:
    from .serve import run_episode

    parser = argparse.ArgumentParser(prog="wajepa closed-loop serve",
                                     description="the simulator of one episode, for a HUGSIM client on its named pipes")
    parser.add_argument("episode_dir", type=Path, help="the episode folder (obs_pipe, plan_pipe, eval.json)")
    parser.add_argument("--world", type=Path, required=True)
    parser.add_argument("--split", required=True)
    parser.add_argument("--log", required=True, help="the log's name")
    parser.add_argument("--start-frame", type=int, default=3)
    parser.add_argument("--window-s", type=float, default=10.0)
    parser.add_argument("--reactive", action="store_true")
    parser.add_argument("--client", nargs=argparse.REMAINDER, default=None,
                        help="launch this client as HUGSIM does (the episode folder appended); default: wait for one")
    parser.add_argument("--timeout", type=float, default=600.0, help="seconds to wait for the client at each message")
    args = parser.parse_args(argv)
    try:
        check_output_dir(args.episode_dir, [args.world], option="episode_dir")
        spec = EpisodeSpec(args.split, args.log, args.start_frame, int(round(args.window_s / PLAN_DT)))
        sim = WorldSim(args.world, spec, reactive=args.reactive)
    except (WorldSimError, OSError, ValueError) as error:
        print(f"wajepa closed-loop serve: error: {error}", file=sys.stderr)
        return 2
    if args.client:
        record = run_episode(sim, args.episode_dir, client_argv=args.client, timeout=args.timeout)
    else:
        print(f"wajepa closed-loop serve: waiting for a client on {args.episode_dir}/obs_pipe", flush=True)
        record = run_episode(sim, args.episode_dir, external=True, timeout=args.timeout)
    print(json.dumps({k: record[k] for k in ("episode", "status", "end", "steps") if k in record}))
    return 0 if record["status"] == "scored" else 1


def closed_loop_cli(argv: Optional[List[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    commands = {"run": run_cli, "serve": serve_cli}
    usage = ("usage: wajepa closed-loop {run,serve} [--help]\n\n"
             "  run    every planner through every episode of a split (--out: the results folder)\n"
             "  serve  the simulator of one episode, for a HUGSIM client")
    if argv[:1] in (["-h"], ["--help"]):
        print(usage)
        return 0
    if not argv or argv[0] not in commands:
        print(usage, file=sys.stderr)
        return 2
    return commands[argv[0]](argv[1:])


__all__ = ["PlannerSpec", "closed_loop_cli", "cv_planner", "run_closed_loop", "study_planners", "summarize"]
