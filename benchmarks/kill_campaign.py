"""Kill campaign: `map build`, `map merge`, `map relocalize` and `map train` killed with SIGKILL
at random moments, and what each kill left.

    nice -n 10 .venv/bin/python benchmarks/kill_campaign.py --kills 52 --seed 0 --out /tmp/kills

Inputs: 12 thinned real Ouster scans (``shared/data/real/balm_ouster``) for build, merge (the
build's map.db twice, or the bag twice: built in merge's scratch folder) and relocalize (the
bag against the build's map.db); a small simulated orchard with revisits for train. Each
command first runs to the end once: its output is the reference and its wall time bounds the
kill moment, drawn uniformly in [0, 0.8 x that time] (seeded; runs are faster than the
first, cold one). Half of the kills replace a
previous output (``--force``), marked so that it can be told from a new one.

After each kill (and once the cleanup watchers of ``slam.leftovers`` are done) the output is
one of ``absent``, ``previous`` (byte for byte), ``new`` (every file there, map.db / the model
loads, the deterministic files equal the reference's) or, failures, ``partial`` (present but
not whole), ``lost`` (a previous output gone); ``finished`` counts runs that ended before
the kill. Leftovers: hidden temporaries beside the output, merge scratch folders, new
``/dev/shm`` entries. Targets: no ``partial``, no ``lost``, no leftover.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import random
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter, defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from slam.leftovers import watcher_pids  # noqa: E402  the checkout's, not an installed copy

BALM_BAG = REPO.parent / "shared" / "data" / "real" / "balm_ouster" / "bag"
ENV = {**os.environ, "SOURCE_DATE_EPOCH": "1700000000"}

# Per command: the files a whole output has, and those that must equal the reference's.
EXPECTED = {
    "build": (("trajectory.tum", "odometry.tum", "keyframes.tum", "loops.csv", "graph.g2o", "map.ply", "map.db",
               "config.yaml", "summary.json"), ("trajectory.tum", "loops.csv", "graph.g2o", "map.ply", "map.db")),
    "merge": (("map.db", "map.ply", "merge.json", "report.html"), ("map.db", "map.ply")),
    "merge-bags": (("map.db", "map.ply", "merge.json", "report.html"), ()),
    # relocalization.csv has each query's time_ms: whole when it has the reference's rows.
    "relocalize": (("relocalized.tum", "relocalization.csv", "odometry.tum", "summary.json"),
                   ("relocalized.tum", "odometry.tum")),
}


def _map(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "pipelines.cli", *args, "--quiet"], cwd=REPO, env=ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _run(*args: str) -> float:
    start = time.perf_counter()
    process = _map(*args)
    _, err = process.communicate()
    if process.returncode != 0:
        raise SystemExit(f"map {' '.join(args)} failed: {err.decode()[-400:]}")
    return time.perf_counter() - start


def _wait_for_watchers(*needles: str) -> None:
    for pid in watcher_pids(*needles):
        try:
            fd = os.pidfd_open(pid)
        except ProcessLookupError:
            continue
        select.select([fd], [], [], 120)
        os.close(fd)


def _snapshot(path: Path) -> dict[str, bytes]:
    if path.is_file():
        return {path.name: path.read_bytes()}
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def _outcome(kind: str, out: Path, previous: dict[str, bytes] | None, reference: Path) -> str:
    if not out.exists():
        return "lost" if previous is not None else "absent"
    now = _snapshot(out)
    if previous is not None and now == previous:
        return "previous"
    if kind == "train":
        from descriptors.learned.model_file import load_model

        try:
            load_model(out)
        except Exception:  # noqa: BLE001 - any refusal is a broken model
            return "partial"
        return "new"
    required, same = EXPECTED[kind]
    if any(name not in now for name in required) or "mark" in now:
        return "partial"
    if any(now[name] != (reference / name).read_bytes() for name in same):
        return "partial"
    if kind == "relocalize" and now["relocalization.csv"].count(b"\n") != (reference / "relocalization.csv").read_bytes().count(b"\n"):
        return "partial"
    if "map.db" in now:
        from slam.database import open_database

        try:
            open_database(out / "map.db")
        except Exception:  # noqa: BLE001
            return "partial"
    return "new"


def _leftovers(out: Path, shm_before: set[str], pid: int) -> list[str]:
    hidden = [p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.")]
    scratch = [p.name for p in Path(tempfile.gettempdir()).glob(f"loopmap-merge-{pid}-*")]
    shm = sorted(set(os.listdir("/dev/shm")) - shm_before)
    return hidden + scratch + shm


def prepare(root: Path) -> dict[str, dict]:
    """The inputs, each command's arguments and reference output, and its unkilled time."""
    from slam.io import open_source, write_bag
    from slam.types import Scan
    from pipelines.simulate import run_simulate

    shutil.rmtree(root, ignore_errors=True)
    root.mkdir(parents=True)
    scans = [Scan(s.index, s.stamp_ns, s.points[::4], s.intensity[::4]) for s in itertools.islice(open_source(BALM_BAG), 12)]
    write_bag(root / "bag", scans)
    sim = root / "sim"
    run_simulate("orchard", sim, seed=3, rows=2, row_length=8.0, cruises=2, max_speed=2.5, scans=300, progress=False)
    bag, db = str(root / "bag"), str(root / "reference-build" / "map.db")
    commands = {
        "build": (("build", bag, "--no-report"), root / "reference-build"),
        "merge": (("merge", db, db), root / "reference-merge"),
        "merge-bags": (("merge", bag, bag), root / "reference-merge-bags"),
        "relocalize": (("relocalize", db, bag, "--no-report"), root / "reference-relocalize"),
        "train": (("train", "sci-dictionary", "--bag", str(sim / "bag"), "--poses", str(sim / "ground_truth.tum"),
                   "--epochs", "1"), root / "reference-train" / "m.safetensors"),
    }
    plan = {}
    for kind, (args, reference) in commands.items():
        reference.parent.mkdir(parents=True, exist_ok=True)
        seconds = _run(*args, "--out", str(reference))
        plan[kind] = {"args": args, "reference": reference, "seconds": seconds}
        print(f"{kind}: reference in {seconds:.1f} s", file=sys.stderr)
    return plan


def kill_once(kind: str, spec: dict, work: Path, rng: random.Random, force: bool) -> dict:
    shutil.rmtree(work, ignore_errors=True)  # a resumed campaign's interrupted run
    work.mkdir(parents=True)
    out = work / ("m.safetensors" if kind == "train" else "out")
    previous = None
    if force:  # a previous output, marked so that a new one can be told from it
        reference = spec["reference"]
        if kind == "train":  # the reference weights with another record: training is deterministic
            from descriptors.learned.model_file import load_model, save_model

            model = load_model(reference)
            model.training = {**model.training, "previous": True}
            save_model(out, model)
        else:
            shutil.copytree(reference, out)
            (out / "mark").write_text("previous")
        previous = _snapshot(out)
    shm = set(os.listdir("/dev/shm"))
    delay = rng.uniform(0.0, 0.8 * spec["seconds"])
    process = _map(*spec["args"], "--out", str(out), *(["--force"] if force else []))
    try:
        process.wait(timeout=delay)
        finished = True
    except subprocess.TimeoutExpired:
        process.send_signal(signal.SIGKILL)
        process.wait()
        finished = False
    _wait_for_watchers(str(work), f"loopmap-merge-{process.pid}-")
    outcome = "finished" if finished else _outcome(kind, out, previous, spec["reference"])
    if finished and process.returncode != 0:
        outcome = "failed"
    return {"command": kind, "force": force, "delay_s": round(delay, 2), "outcome": outcome,
            "leftovers": _leftovers(out, shm, process.pid)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--kills", type=int, default=52)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path(tempfile.gettempdir()) / "kill_campaign")
    parser.add_argument("--resume", type=Path, help="the stderr of an interrupted campaign (same seed): its runs count")
    args = parser.parse_args()
    if args.resume is None:
        shutil.rmtree(args.out, ignore_errors=True)
    args.out.mkdir(parents=True, exist_ok=True)
    plan = prepare(args.out / "inputs")
    rng = random.Random(args.seed)
    results: list[dict] = []
    if args.resume is not None:
        results = [json.loads(line) for line in args.resume.read_text().splitlines() if line.startswith('{"command"')]
        for _ in results:  # the draws those runs made: whether to --force, the moment
            rng.random(), rng.random()
    # Train is the slowest: a sixth of the runs; build, whose moments are the most varied, a third.
    cycle = ["build", "merge", "relocalize", "merge-bags", "build", "train"]
    for i in itertools.count(len(results)):  # until --kills runs were killed (a run may end before its moment)
        if sum(r["outcome"] != "finished" for r in results) >= args.kills or i >= 2 * args.kills:
            break
        kind = cycle[i % len(cycle)]
        result = kill_once(kind, plan[kind], args.out / f"kill{i:03d}", rng, force=rng.random() < 0.5)
        results.append(result)
        print(json.dumps(result), file=sys.stderr)
        if result["outcome"] not in ("partial", "lost"):  # kept to be looked at
            shutil.rmtree(args.out / f"kill{i:03d}", ignore_errors=True)
    (args.out / "kills.json").write_text(json.dumps(results, indent=1) + "\n")

    outcomes = ["absent", "previous", "new", "finished", "partial", "lost", "failed"]
    table = defaultdict(Counter)
    for r in results:
        table[r["command"]][r["outcome"]] += 1
        table[r["command"]]["runs"] += 1
        table[r["command"]]["leftovers"] += bool(r["leftovers"])
    print(f"{sum(r['outcome'] != 'finished' for r in results)} kills in {len(results)} runs (seed {args.seed})")
    print("| command | runs | " + " | ".join(outcomes) + " | with leftovers |")
    print("|---|" + "---|" * (len(outcomes) + 2))
    for kind in plan:
        row = table[kind]
        print(f"| {kind} ({plan[kind]['seconds']:.0f} s unkilled) | {row['runs']} | "
              + " | ".join(str(row[o]) for o in outcomes) + f" | {row['leftovers']} |")
    total = Counter()
    for row in table.values():
        total.update(row)
    print(f"| all | {total['runs']} | " + " | ".join(str(total[o]) for o in outcomes) + f" | {total['leftovers']} |")


if __name__ == "__main__":
    main()
