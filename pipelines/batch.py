"""`map batch`: many bags built on Ray, one task per bag, then one N-session merge.

What runs where (docs/batch.md):

* the **driver** (the `map batch` process) expands the inputs, submits one task per bag, shows
  the progress, writes ``DIR/batch.json`` and runs the merge's candidate search and its one
  pose graph;
* a **build task** (any node) checks whether the bag's outputs exist under the same key,
  else runs ``map build`` (``pipelines.build.BuildPipeline``) into ``DIR/sessions/NAME/``.
  ``DIR`` must be storage every node reaches: only paths and small summaries travel through
  Ray's object store, never point clouds;
* the merge's **verification tasks** (any node) read two sessions' map.db from ``DIR`` and
  return the loops they accepted.

Resumability: a session's key is the bag's content hash and the config's digest
(``LoopmapConfig.digest``, with the per-bag thread count in it), written last into
``DIR/sessions/NAME/session.json``; a task finding the same key with a map.db beside it
returns at once. A build killed half-way leaves only its staging folder, which the next
attempt removes. The merge is redone only when the set of session keys changed.
"""

from __future__ import annotations

import glob
import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

from slam.errors import InputError

BAG_SUFFIXES = (".mcap", ".db3", ".bag")
LIST_SUFFIXES = (".txt", ".list")
SCAN_SUFFIXES = (".bin", ".pcd", ".ply")
SAMPLE_BYTES = 1 << 20
SAMPLES = 16
# Memory a build task declares: a build streams its bag, so its peak is mostly the keyframes'
# places and map segments, which grow with the route and so with the bag. Measured peaks
# (docs/benchmarks.md, benchmarks/bench_batch.py): 535-745 MiB for bags of 28-900 MB.
MEMORY_BASE_BYTES = 768 << 20
MEMORY_PER_BAG_BYTE = 0.5


@dataclass
class BatchResult:
    exit_code: int
    bags: list[dict]
    merge: dict | None
    out: Path


# -- inputs ----------------------------------------------------------------------------------------

def _is_bag(path: Path) -> bool:
    if path.is_file():
        return path.suffix in BAG_SUFFIXES
    if not path.is_dir():
        return False
    if (path / "metadata.yaml").is_file():
        return True  # a rosbag2 folder
    return any(p.suffix in SCAN_SUFFIXES for p in path.iterdir() if p.is_file())


def expand_inputs(inputs: Sequence[str | Path]) -> list[Path]:
    """Bags from INPUTS: bags (files, rosbag2 or scan folders), globs, folders of bags (and of
    `map simulate` outputs, whose bag is ``bag/``) and text files listing any of these, one a
    line (``#`` comments; relative to the file). Paths that do not exist are kept: their task
    reports them."""
    bags: list[Path] = []
    for item in inputs:
        text = str(item)
        if any(ch in text for ch in "*?[") and not Path(text).exists():
            matches = sorted(glob.glob(text, recursive=True))
            if not matches:
                raise InputError(f"{text} matches no file")
            bags.extend(expand_inputs(matches))
            continue
        path = Path(text)
        if path.is_file() and path.suffix in LIST_SUFFIXES:
            lines = [line.split("#", 1)[0].strip() for line in path.read_text().splitlines()]
            bags.extend(expand_inputs([str(path.parent / line) for line in lines if line]))
        elif path.is_dir() and not _is_bag(path):
            found = []
            for child in sorted(path.iterdir()):
                if _is_bag(child):
                    found.append(child)
                elif child.is_dir() and _is_bag(child / "bag"):
                    found.append(child / "bag")
            if not found:
                raise InputError(f"{path} holds no bag")
            bags.extend(found)
        else:
            bags.append(path)
    unique: list[Path] = []
    for bag in bags:
        if bag.absolute() not in (b.absolute() for b in unique):
            unique.append(bag)
    return unique


def content_hash(path: Path, mode: str = "sample") -> str:
    """The bag's content hash: ``full`` streams every byte through SHA-256; ``sample`` (the
    default) hashes each file's size and 16 evenly spaced 1 MiB pieces (all of a file under
    16 MiB), name- and mtime-independent. A bag is written once, so a changed bag changes
    its size or its sampled bytes; ``full`` is for when that cannot be assumed."""
    path = Path(path)
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    if not files:
        raise InputError(f"{path} holds no file")
    digest = hashlib.sha256(mode.encode())
    for file in files:
        size = file.stat().st_size
        name = "" if file == path else str(file.relative_to(path))
        digest.update(f"{name}\0{size}\0".encode())
        with open(file, "rb") as f:
            if mode == "full" or size <= SAMPLES * SAMPLE_BYTES:
                while chunk := f.read(8 << 20):
                    digest.update(chunk)
            else:
                step = (size - SAMPLE_BYTES) // (SAMPLES - 1)
                for k in range(SAMPLES):
                    f.seek(k * step)
                    digest.update(f.read(SAMPLE_BYTES))
    return f"{mode}:{digest.hexdigest()}"


def _bag_bytes(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    if path.is_dir():
        return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
    return 0


def memory_estimate(size_bytes: int) -> int:
    """Bytes of memory a build task declares to Ray (see MEMORY_BASE_BYTES)."""
    return int(MEMORY_BASE_BYTES + MEMORY_PER_BAG_BYTE * size_bytes)


# -- the build task --------------------------------------------------------------------------------

def _one_line(exc: BaseException) -> str:
    from slam.errors import LoopmapError

    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    if isinstance(exc, LoopmapError):
        return text or type(exc).__name__
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _node() -> str | None:
    try:
        import ray

        return ray.get_runtime_context().get_node_id() if ray.is_initialized() else None
    except Exception:  # noqa: BLE001  (outside Ray, or a Ray without the call)
        return None


def build_session(bag: str, out_dir: str, config: dict, hash_mode: str = "sample", report: bool = True) -> dict:
    """Build one bag into ``out_dir`` unless its outputs exist under the same key; a
    summary, never raising for the bag's own failures (they are the batch's to list)."""
    start, cpu_start = time.perf_counter(), time.process_time()
    out = Path(out_dir)
    result = {"input": bag, "out": out_dir, "node": _node(), "pid": os.getpid()}
    try:
        from slam.config import LoopmapConfig

        resolved = LoopmapConfig(**config)
        if not Path(bag).exists():
            raise InputError(f"{bag} does not exist")
        key = {"content_hash": content_hash(Path(bag), hash_mode), "config_digest": resolved.digest()}
        result.update(key)
        marker = out / "session.json"
        if marker.is_file() and (out / "map.db").is_file():
            previous = json.loads(marker.read_text())
            if all(previous.get(k) == v for k, v in key.items()):
                result.update(status="reused", summary=previous.get("summary", {}))
                return result
        # A build killed before its rename leaves its staging folder (pipelines.output).
        for stale in out.parent.glob(f".{out.name}.tmp-*"):
            shutil.rmtree(stale, ignore_errors=True)
        from pipelines.build import BuildPipeline

        summary = BuildPipeline(Path(bag), resolved, out, force=True, progress=False, report=report).run()
        brief = {k: summary.get(k) for k in ("scans", "keyframes", "travel_m", "accepted_loops", "wall_seconds", "warnings")}
        # Written last: its presence says the outputs beside it are complete.
        temporary = out / ".session.json.tmp"
        temporary.write_text(json.dumps({**key, "input": bag, "summary": brief}, indent=2) + "\n")
        temporary.rename(marker)
        result.update(status="built", summary=brief)
    except Exception as exc:  # noqa: BLE001  any failure of this bag, listed by the batch
        result.update(status="failed", error=_one_line(exc))
    import resource

    result["seconds"] = round(time.perf_counter() - start, 3)
    result["cpu_seconds"] = round(time.process_time() - cpu_start, 3)  # all of this process's threads
    # The worker's peak over its life (Ray reuses workers): an upper bound of this task's.
    result["worker_max_rss_mib"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    return result


# -- the driver ------------------------------------------------------------------------------------

def _names(bags: Sequence[Path]) -> list[str]:
    from pipelines.merge import _unique_names, session_name

    return _unique_names([session_name(bag) for bag in bags])


def _connect(address: str | None, num_cpus: int | None):
    """Ray, joined (``address``), already initialized by the caller, or started locally.
    Returns (ray, origin): ``"local"`` (this call started a Ray of this process's own),
    ``"joined"`` (this call joined the cluster at ``address``) or ``"caller"`` (Ray was
    initialized before: by the program calling `run_batch`, which also shuts it down)."""
    import ray

    if ray.is_initialized():
        return ray, "caller"
    if address:
        ray.init(address=address, log_to_driver=False)
        return ray, "joined"
    # "local": a new Ray of this machine's own, whatever cluster runs here (ray.init()
    # alone would join the last `ray start`ed one). Only paths and summaries are put in
    # the object store: a small one will do.
    ray.init(address="local", num_cpus=num_cpus or os.cpu_count(), include_dashboard=False, log_to_driver=False,
             object_store_memory=128 << 20)
    return ray, "local"


class _Progress:
    """One line across bags: done, failed, in flight, ETA (rich, on stderr)."""

    def __init__(self, total: int, enabled: bool) -> None:
        self.enabled = enabled
        self.total = total
        if enabled:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

            self.bar = Progress(
                TextColumn("map batch"), BarColumn(), MofNCompleteColumn(),
                TextColumn("{task.fields[counts]}"), TextColumn("ETA"), TimeRemainingColumn(),
                console=Console(stderr=True),
            )
            self.task = self.bar.add_task("bags", total=total, counts="")

    def __enter__(self) -> "_Progress":
        if self.enabled:
            self.bar.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        if self.enabled:
            self.bar.__exit__(*exc)

    def update(self, done: int, failed: int, running: int) -> None:
        if self.enabled:
            self.bar.update(self.task, completed=done + failed,
                            counts=f"{done} done, {failed} failed, {running} running")


def _workers_have_policy(ray, origin: str, policy: str) -> bool:
    """Whether every worker runs with OpenMP wait policy ``policy`` without a runtime_env.

    * ``"local"``: yes. This process started the Ray a moment ago (``address="local"``): one
      node, whose raylet, and the workers it forks, inherited this process's environment.
    * ``"joined"``: no. Nodes of `ray start` have the environment of wherever they were
      started, and more may join during the batch.
    * ``"caller"``: asked of the Ray itself, through public calls only: one node alive, and a
      task on it (no runtime_env, no CPU) sees ``policy``. All workers of a node are forked by
      its one raylet, so one answers for all. A Ray started in this process before the
      policy changed, or a `ray start`ed node of another policy, answers no; so does any
      failure of the check (shipping the runtime_env is always correct, only slower). A node
      that joins after the check is not asked: a caller whose cluster may grow passes
      ``address`` to `run_batch` instead of initializing Ray."""
    if origin == "local":
        return True
    if origin != "caller":
        return False
    try:
        if sum(bool(n.get("Alive")) for n in ray.nodes()) != 1:
            return False
        probe = ray.remote(_omp_wait_policy).options(num_cpus=0, max_retries=1)
        return ray.get(probe.remote()) == policy
    except Exception:  # noqa: BLE001  (a failed check: ship the environment)
        return False


def _omp_wait_policy() -> str | None:
    return os.environ.get("OMP_WAIT_POLICY")


def _environment_option(ray, origin: str) -> dict:
    """The tasks' ``runtime_env`` option, ``{}`` or ``{"runtime_env": ...}``: workers of every
    node run with the driver's OpenMP wait policy (the `map` command sets PASSIVE: spinning
    OpenMP threads burn the cores the other tasks of the node need; nodes started by
    `ray start` would not have it), PASSIVE where the driver sets none. ``origin``: how this
    process came to Ray (`_connect`).

    ``{}`` where the workers have the driver's policy already (`_workers_have_policy`): Ray
    reuses a worker only for tasks of its own runtime_env, and the prestarted workers have
    none, so a runtime_env would make the first task of each worker wait for a new process."""
    policy = os.environ.get("OMP_WAIT_POLICY")
    if policy is not None and _workers_have_policy(ray, origin, policy):
        return {}
    return {"runtime_env": {"env_vars": {"OMP_WAIT_POLICY": policy or "PASSIVE"}}}


def _build_all(ray, jobs: list[dict], threads: int, max_retries: int, progress: bool, build: Callable,
               environment: dict) -> list[dict]:
    remote = ray.remote(build)
    # No more than the largest node has: a task no node can hold would wait for ever.
    largest = max((n["Resources"].get("memory", 0) for n in ray.nodes() if n.get("Alive")), default=0)
    refs = {}
    for job in jobs:
        memory = min(memory_estimate(job["bytes"]), int(largest)) if largest else memory_estimate(job["bytes"])
        options = dict(num_cpus=threads, memory=memory, max_retries=max_retries,
                       retry_exceptions=False, name=f"build {job['name']}", **environment)
        ref = remote.options(**options).remote(job["input"], job["out"], job["config"], job["hash_mode"], job["report"])
        refs[ref] = job
    slots = max(1, int(ray.cluster_resources().get("CPU", 1) // threads))
    results: dict[str, dict] = {}
    pending = list(refs)
    done = failed = 0
    with _Progress(len(jobs), progress) as bar:
        bar.update(0, 0, min(slots, len(pending)))
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            job = refs[ready[0]]
            try:
                result = ray.get(ready[0])
            except ray.exceptions.RayError as exc:  # the worker died more than max_retries times
                result = {"input": job["input"], "out": job["out"], "status": "failed",
                          "error": f"worker died ({max_retries + 1} attempts): {_one_line(exc)}"}
            result["name"] = job["name"]
            results[job["name"]] = result
            failed += result["status"] == "failed"
            done += result["status"] != "failed"
            bar.update(done, failed, min(slots, len(pending)))
    return [results[job["name"]] for job in jobs]


def ray_verifier(ray, max_retries: int, environment: dict | None = None):
    """A ``pipelines.merge.Verifier`` running each job as a Ray task (1 CPU), with the
    ``environment`` option (`_environment_option`; by default that of a Ray the caller
    initialized)."""
    from pipelines.merge import verify_candidates

    if environment is None:
        environment = _environment_option(ray, "caller")
    remote = ray.remote(verify_candidates).options(num_cpus=1, max_retries=max_retries, **environment)

    def verify(jobs, loops_config):
        config = ray.put(loops_config)
        return ray.get([remote.remote(job, config) for job in jobs])

    return verify


def _merge_key(sessions: Sequence[dict], digest: str) -> str:
    text = json.dumps([[s["name"], s.get("content_hash")] for s in sessions] + [digest])
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _write_json(path: Path, data: dict) -> None:
    temporary = path.with_name(f".{path.name}.tmp")
    temporary.write_text(json.dumps(data, indent=2) + "\n")
    temporary.rename(path)


def run_batch(
    inputs: Sequence[str | Path],
    out: Path,
    config,
    address: str | None = None,
    num_cpus: int | None = None,
    threads: int = 1,
    max_retries: int = 2,
    hash_mode: str = "sample",
    report: bool = True,
    merge: bool = True,
    progress: bool = True,
    build: Callable[..., dict] = build_session,
) -> BatchResult:
    """Build every bag of ``inputs`` into ``out/sessions/NAME`` (Ray tasks), then merge the
    sessions into ``out/merged``. ``build`` is the task body (``build_session``'s signature).
    Exit code: 0 every bag built, 3 some failed (or the merge did), 2 none built."""
    if threads < 1:
        raise InputError("--threads must be 1 or more")
    if hash_mode not in ("sample", "full"):
        raise InputError(f"unknown hash mode {hash_mode!r}: sample or full")
    bags = expand_inputs(inputs)
    if not bags:
        raise InputError("no input bag")
    out = Path(out).absolute()
    if out.exists() and not out.is_dir():
        raise InputError(f"{out} exists and is not a folder")
    (out / "sessions").mkdir(parents=True, exist_ok=True)
    # The thread count is part of the config, so of its digest: a session's key.
    config = config.model_copy(update={"odometry": config.odometry.model_copy(update={"max_threads": threads})})
    config_dict = config.model_dump(mode="json")
    jobs = [
        {"name": name, "input": str(bag.absolute()), "out": str(out / "sessions" / name), "config": config_dict,
         "hash_mode": hash_mode, "report": report, "bytes": _bag_bytes(bag)}
        for name, bag in zip(_names(bags), bags)
    ]
    start = time.perf_counter()
    ray, origin = _connect(address, num_cpus)
    try:
        environment = _environment_option(ray, origin)
        results = _build_all(ray, jobs, threads, max_retries, progress, build, environment)
        build_seconds = time.perf_counter() - start
        succeeded = [r for r in results if r["status"] != "failed"]
        failed = [r for r in results if r["status"] == "failed"]
        exit_code = 0 if not failed else (2 if not succeeded else 3)
        record = {
            "format": "loopmap-batch-1", "out": str(out), "config_digest": config.digest(),
            "threads_per_bag": threads, "hash_mode": hash_mode, "runtime_env": environment.get("runtime_env"),
            "bags": results,
            "succeeded": [r["name"] for r in succeeded], "failed": [r["name"] for r in failed],
            "build_seconds": round(build_seconds, 3), "exit_code": exit_code,
        }
        merge_summary = None
        if merge and len(succeeded) >= 2:
            merge_summary = _merge(ray, succeeded, failed, results, out, config, max_retries, record, environment)
            if "error" in merge_summary and exit_code == 0:
                exit_code = record["exit_code"] = 3
        elif merge:
            record["merge"] = {"skipped": f"{len(succeeded)} session built: nothing to merge"}
        _write_json(out / "batch.json", record)
    finally:
        if origin != "caller":
            ray.shutdown()
    return BatchResult(exit_code, results, merge_summary, out)


def _merge(ray, succeeded, failed, results, out: Path, config, max_retries: int, record: dict,
           environment: dict) -> dict:
    """The N-session merge into ``out/merged``, skipped when it holds the merge of the same
    session keys already."""
    from pipelines.merge import SessionInput, merge_sessions

    merged = out / "merged"
    key = _merge_key(succeeded, config.digest())
    previous = merged / "merge.json"
    start = time.perf_counter()
    if previous.is_file() and json.loads(previous.read_text()).get("batch", {}).get("key") == key:
        summary = json.loads(previous.read_text())
        record["merge"] = {"status": "reused", "out": str(merged), "key": key}
        return summary
    sessions = [
        SessionInput(r["name"], r["input"], Path(r["out"]) / "map.db", Path(r["out"])) for r in succeeded
    ]
    notes = {
        "key": key, "bags": len(results), "succeeded": [r["name"] for r in succeeded],
        "reused": [r["name"] for r in succeeded if r["status"] == "reused"],
        "failed": [{"name": r["name"], "input": r["input"], "error": r.get("error", "")} for r in failed],
    }
    try:
        summary = merge_sessions(sessions, merged, config, force=True, verify=ray_verifier(ray, max_retries, environment),
                                 batch=notes)
    except Exception as exc:  # noqa: BLE001  the sessions stay; the merge can be rerun
        record["merge"] = {"status": "failed", "error": _one_line(exc)}
        return {"error": _one_line(exc)}
    record["merge"] = {
        "status": "merged", "out": str(merged), "key": key, "seconds": round(time.perf_counter() - start, 3),
        "components": summary["components"], "apart": summary["apart"],
    }
    return summary
