#!/usr/bin/env python
"""The study's training and sampling throughput, against a reference commit, side by side in one run.

What is timed is what ``wajepa study`` runs, through its own code path, at its settings (the CPU-sized
WA-JEPA of ``StudySettings``, batch 16, 32 x 64 images), on the ``--quick`` study world:

- Stage-2 training: the agent, NAVSIM's default collate and the Lightning loop of ``train_agent``
  (forward, ``compute_loss``, backward, AdamW, the EMA callback), samples per second;
- Stage-1 training: ``run_stage1`` (``wajepa pretrain``'s entry point), samples per second;
- 10-seed sampling: ``sample_test`` on the held-out scenes, scenes per second.

Each measurement runs in a fresh process whose ``PYTHONPATH`` is either this tree or a git worktree of
``--reference`` (default ``d0f6664``, the code before the study's speed work), alternately, ``--repeat``
times; the medians are compared. Two layouts of the machine are measured for this tree: one process with
all ``--threads`` torch threads (how the reference study ran), and ``--threads`` processes with one
thread each running at once (``wajepa study --jobs``), whose throughputs add up.

Before timing, the two trees' maths is compared on the same batch and seed: the Stage-2 loss, every
gradient, and the 10-seed sampled trajectories must agree to 1e-5. The script ends with a torch profiler
table of one Stage-2 step of this tree, grouped by where the time goes.

    python scripts/bench_study_step.py                    # ~10 minutes on 2 cores
    python scripts/bench_study_step.py --repeat 1 --stage2-steps 30 --json bench.json
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# The child measures one thing in the tree on its PYTHONPATH; it uses only APIs both trees have.
CHILD = r'''
import json, sys, time
import numpy as np, torch
args = json.loads(sys.argv[1])
torch.set_num_threads(args["threads"])
from pathlib import Path
from navsim_wajepa.study.protocol import StudySettings, planner
from navsim_wajepa.study import run as R
from navsim_wajepa.agent.agent import WAJEPAAgent
from navsim_wajepa.agent.config import WAJEPAAgentConfig
from navsim_wajepa.agent.normalization import compute_action_stats
from navsim_wajepa.devkit.training import train_agent
from navsim_wajepa.agent import config as agent_config_module
import pytorch_lightning as pl
tree = Path(args["tree"]).resolve()
if tree not in Path(agent_config_module.AGENT_CONFIG_DIR).resolve().parents:
    raise SystemExit(f"the agent presets come from {agent_config_module.AGENT_CONFIG_DIR}, not from {tree}: "
                     "install this tree (pip install -e .) before benchmarking it")

s = StudySettings.quick().with_overrides(stage1_steps=args["stage1_steps"], stage2_steps=args["stage2_steps"])
root = Path(args["world"])
data = R.StudyData.load(root, s, WAJEPAAgent(R.SAMPLING, WAJEPAAgentConfig(**{**s.agent, "image_size": s.image_size})), progress=False)
train = data.stacked(data.train_set, ("ego_state", "history_actions", "trajectory"))  # features now in memory
stats = compute_action_stats(train["trajectory"].numpy())

def new_agent(seed=0):
    torch.manual_seed(seed)
    return WAJEPAAgent(R.SAMPLING, R.agent_config(s, planner("wajepa"), stats, None))

class Clock(pl.Callback):  # times the steady state: from the end of step 5 to the end of the fit
    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        if trainer.global_step == 5:
            self.t0, self.step0 = time.perf_counter(), trainer.global_step
    def on_train_end(self, trainer, pl_module):
        self.seconds, self.steps = time.perf_counter() - self.t0, trainer.global_step - self.step0

out = {}
what = args["what"]
if what == "stage2":
    clock = Clock()
    train_agent(new_agent(), data.train_set, max_epochs=100000, max_steps=s.stage2_steps + 5, batch_size=s.batch_size,
                seed=0, progress=False, extra_callbacks=[clock])
    out["samples_per_s"] = clock.steps * s.batch_size / clock.seconds
elif what == "stage1":
    t0 = time.perf_counter()
    R.run_stage1(root, Path(args["tmp"]) / "stage1", s, {}, 0)
    out["samples_per_s"] = s.stage1_steps * s.batch_size / (time.perf_counter() - t0)
elif what == "sampling":
    agent = new_agent()
    R.sample_test(agent, data, list(range(10)))  # warm-up
    t0 = time.perf_counter()
    preds = R.sample_test(agent, data, list(range(10)))
    out["scenes_per_s"] = preds.shape[1] / (time.perf_counter() - t0)
elif what == "identity":
    agent = new_agent()
    agent.train()
    loader = torch.utils.data.DataLoader(data.train_set, batch_size=s.batch_size, shuffle=False)
    features, targets = next(iter(loader))
    torch.manual_seed(123)
    loss = agent.compute_loss(features, targets, agent.forward(features))
    loss.backward()
    grads = {n: p.grad.detach().numpy() for n, p in agent.named_parameters() if p.grad is not None}
    agent.eval()
    test = next(iter(torch.utils.data.DataLoader(data.test_set, batch_size=8, shuffle=False)))[0]
    trajectories = agent.sample_trajectories(test, list(range(10))).numpy()
    np.savez(Path(args["tmp"]) / "identity.npz", loss=loss.detach().numpy(), trajectories=trajectories,
             **{"grad/" + n: g for n, g in grads.items()})
print("RESULT " + json.dumps(out))
'''


def child(tree: Path, what: str, world: Path, threads: int, args, tmp: Path, concurrent: int = 1) -> list:
    """Run the child ``concurrent`` times at once; returns each one's result dict."""
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": str(threads)}
    payload = json.dumps({"what": what, "world": str(world), "tree": str(tree), "threads": threads, "stage1_steps": args.stage1_steps,
                          "stage2_steps": args.stage2_steps, "tmp": str(tmp)})
    procs = []
    for i in range(concurrent):
        work = tmp / f"job{i}"
        work.mkdir(parents=True, exist_ok=True)
        procs.append(subprocess.Popen([sys.executable, "-c", CHILD, payload.replace(str(tmp), str(work))], env=env,
                                      cwd=str(work), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    results = []
    for proc in procs:
        stdout, stderr = proc.communicate()
        lines = [line for line in stdout.splitlines() if line.startswith("RESULT ")]
        if proc.returncode != 0 or not lines:
            raise RuntimeError(f"{what} in {tree} failed (exit {proc.returncode}):\n{stderr[-3000:]}")
        results.append(json.loads(lines[-1][len("RESULT "):]))
    return results


def compare_maths(reference: Path, world: Path, args, tmp: Path) -> dict:
    """Loss, gradients and sampled trajectories of the two trees on the same batch, weights and seeds."""
    import numpy as np

    arrays = {}
    for name, tree in (("reference", reference), ("new", REPO)):
        child(tree, "identity", world, 1, args, tmp / name)
        with np.load(tmp / name / "job0" / "identity.npz") as data:
            arrays[name] = {k: data[k] for k in data.files}
    ref, new = arrays["reference"], arrays["new"]
    if set(ref) != set(new):
        raise AssertionError(f"the trees differ in their parameters: {sorted(set(ref) ^ set(new))[:5]}")
    worst = {k: float(np.max(np.abs(ref[k] - new[k]) / (1.0 + np.abs(ref[k])))) for k in ref}
    report = {"loss": worst["loss"], "trajectories": worst["trajectories"],
              "gradients": max(v for k, v in worst.items() if k.startswith("grad/"))}
    print(f"identity (max |a - b| / (1 + |a|)): loss {report['loss']:.1e}, gradients {report['gradients']:.1e}, "
          f"10-seed trajectories {report['trajectories']:.1e}")
    bad = {k: v for k, v in report.items() if v > 1e-5}
    if bad:
        raise AssertionError(f"the new code's maths differs from {args.reference} by more than 1e-5: {bad}")
    return report


def profile_step(world: Path, threads: int) -> str:
    """A torch profiler table of one Stage-2 step of this tree, grouped by where the time goes."""
    code = r'''
import sys, time, torch
torch.set_num_threads(int(sys.argv[2]))
from pathlib import Path
from torch.profiler import profile, ProfilerActivity
from navsim_wajepa.study.protocol import StudySettings, planner
from navsim_wajepa.study import run as R
from navsim_wajepa.agent.agent import WAJEPAAgent
from navsim_wajepa.agent.config import WAJEPAAgentConfig
from navsim_wajepa.agent.normalization import compute_action_stats
s = StudySettings.quick()
data = R.StudyData.load(Path(sys.argv[1]), s, WAJEPAAgent(R.SAMPLING, WAJEPAAgentConfig(**{**s.agent, "image_size": s.image_size})), progress=False)
stats = compute_action_stats(data.stacked(data.train_set, ("trajectory",))["trajectory"].numpy())
agent = WAJEPAAgent(R.SAMPLING, R.agent_config(s, planner("wajepa"), stats, None)); agent.train()
opt = agent.get_optimizers()["optimizer"]
loader = torch.utils.data.DataLoader(data.train_set, batch_size=s.batch_size, shuffle=True, drop_last=True)
def step():
    with torch.profiler.record_function("## data + collate"):
        features, targets = next(iter(loader))
    loss = agent.compute_loss(features, targets, agent.forward(features))
    opt.zero_grad()
    loss.backward()
    with torch.profiler.record_function("## AdamW"):
        opt.step()
    with torch.profiler.record_function("## EMA"):
        agent.model.update_target_encoder(0.99)
for _ in range(3): step()
with profile(activities=[ProfilerActivity.CPU]) as prof:
    t0 = time.perf_counter()
    for _ in range(5): step()
    wall = (time.perf_counter() - t0) / 5 * 1e3
groups = {"attention (SDPA)": 0.0, "matmuls (mm, addmm, bmm)": 0.0, "patch-embedding convolution": 0.0,
          "AdamW": 0.0, "EMA": 0.0, "data + collate": 0.0, "element-wise, norms, copies": 0.0}
for e in prof.key_averages():
    ms = e.self_cpu_time_total / 1e3 / 5
    n = e.key
    if n.startswith("## "):
        continue
    if "scaled_dot_product" in n or "flash_attention" in n:
        groups["attention (SDPA)"] += ms
    elif n in ("aten::mm", "aten::addmm", "aten::bmm", "aten::matmul", "aten::linear"):
        groups["matmuls (mm, addmm, bmm)"] += ms
    elif "convolution" in n:
        groups["patch-embedding convolution"] += ms
    else:
        groups["element-wise, norms, copies"] += ms
spans = {e.key[3:]: e.cpu_time_total / 1e3 / 5 for e in prof.key_averages() if e.key.startswith("## ")}
for name in ("AdamW", "EMA", "data + collate"):  # their ops, moved out of the operator groups
    groups[name] = spans.get(name, 0.0)
    groups["element-wise, norms, copies"] -= spans.get(name, 0.0)
ops = sum(groups.values())
groups["Python, dispatch and autograd overhead"] = max(wall - ops, 0.0)
print(f"| where the time of one Stage-2 step goes ({wall:.1f} ms, {sys.argv[2]} thread(s)) | ms | share |")
print("|---|---|---|")
for k, v in sorted(groups.items(), key=lambda kv: -kv[1]):
    print(f"| {k} | {v:.1f} | {100 * v / wall:.0f}% |")
'''
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run([sys.executable, "-c", code, str(world), str(threads)], env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"profile failed:\n{proc.stderr[-3000:]}")
    return "\n".join(line for line in proc.stdout.splitlines() if line.startswith("|"))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--reference", default="d0f6664", help="the commit to compare against (default d0f6664)")
    parser.add_argument("--threads", type=int, default=2, help="cores to use (default 2)")
    parser.add_argument("--repeat", type=int, default=2, help="alternating repetitions per measurement (medians)")
    parser.add_argument("--stage2-steps", type=int, default=60, help="timed Stage-2 steps (after 5 warm-up steps)")
    parser.add_argument("--stage1-steps", type=int, default=30)
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args(argv)
    if args.threads < 1 or args.repeat < 1 or args.stage2_steps < 1 or args.stage1_steps < 1:
        parser.error("--threads, --repeat, --stage2-steps and --stage1-steps must be positive")
    sys.path.insert(0, str(REPO))
    from navsim_wajepa.fileio import atomic_write_text
    from navsim_wajepa.study.protocol import StudySettings
    from navsim_wajepa.study.run import write_study_world

    known = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--verify", "--quiet", f"{args.reference}^{{commit}}"],
                           capture_output=True, text=True)
    if known.returncode != 0:
        parser.error(f"--reference {args.reference}: not a commit of {REPO} (a clone needs its history: git fetch --unshallow)")
    tmp = Path(tempfile.mkdtemp(prefix="bench_study_step_"))
    reference = tmp / "reference"
    # SIGTERM (a session's end, a scheduler) unwinds like Ctrl-C, so the reference worktree is always removed
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    try:
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(reference), args.reference],
                       check=True, capture_output=True)
        # the installed package maps navsim_wajepa.agent_configs to this tree's agent_configs/: give the reference
        # tree its own, so that each tree reads its own presets
        (reference / "navsim_wajepa" / "agent_configs").symlink_to("../agent_configs")
        world = tmp / "world"
        write_study_world(world, StudySettings.quick(), progress=False)
        identity = compare_maths(reference, world, args, tmp / "identity")
        layouts = [("reference", reference, args.threads, 1), ("new", REPO, args.threads, 1)]
        if args.threads > 1:
            layouts.append(("new, --jobs", REPO, 1, args.threads))
        figures = {}
        for what, unit in (("stage2", "samples_per_s"), ("stage1", "samples_per_s"), ("sampling", "scenes_per_s")):
            runs = {name: [] for name, *_ in layouts}
            for r in range(args.repeat):
                for name, tree, threads, jobs in layouts:
                    results = child(tree, what, world, threads, args, tmp / f"{what}_{name.replace(', ', '_')}_{r}", jobs)
                    runs[name].append(sum(x[unit] for x in results))
            figures[what] = {name: statistics.median(v) for name, v in runs.items()}
            base = figures[what]["reference"]
            cells = ", ".join(f"{name} {v:.1f} ({v / base:.2f}x)" for name, v in figures[what].items())
            print(f"{what} [{unit.replace('_', ' ')}]: {cells}", flush=True)
        table = profile_step(world, args.threads)
        print()
        print(table)
        if args.json:
            atomic_write_text(args.json, json.dumps({"reference": args.reference, "threads": args.threads,
                                                     "identity": identity, "figures": figures, "profile": table}, indent=1))
    finally:
        # twice --force: a worktree whose 'git worktree add' was stopped half-way is still locked
        subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", "--force", str(reference)], capture_output=True)
        shutil.rmtree(tmp, ignore_errors=True)
        subprocess.run(["git", "-C", str(REPO), "worktree", "prune"], capture_output=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
