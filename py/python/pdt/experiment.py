"""Experiments on this machine or on a Ray cluster.

::

    import pdt.experiment
    pdt.experiment.run("experiments/smoke.toml")                    # pdt experiment, here
    pdt.experiment.run("experiments/table1.toml", executor="ray")   # the same graph on Ray

    python -m pdt.experiment experiments/table1.toml --ray auto     # a running cluster
    python -m pdt.experiment experiments/smoke.toml --ray           # a Ray started here

The graph, its job ids, typed jobs and thread counts are ``pdt experiment``'s (``--dry-run``
prints them); both executors write the same ``runs/NAME/JOB-ID/`` files and end with the same
``pdt report``, and since a job's result depends only on the job (seeds and thread count
included) both give the same table.

On Ray every job is one task (``num_cpus`` = the job's threads) that waits for its dependencies'
results as object refs. The task is the typed job itself (the plan's JSON value): a worker
writes it as ``JOB-ID/job.json`` in a temporary directory laid out as ``runs/NAME/`` (the job's
paths are relative to it), runs ``python -m pdt job JOB-ID/job.json`` there, and returns the
job's files (summary, metrics, config, checkpoint; a dataset it built) through the object
store; only the driver writes ``runs/``, so the cluster needs no shared filesystem. The
datasets the jobs read go the same way, sent once each and kept on every node under the
temporary directory, keyed by their content. Each node needs ``pip install "pdt-py[ray]"``.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Union

from . import _pdt
from .results import ExperimentSummary

PathLike = Union[str, "os.PathLike[str]"]

# The files of a job directory, as pdt-lab names them.
_FILES = _pdt.experiment_files()
SUMMARY, JOB, COMMAND = _FILES["summary"], _FILES["job"], _FILES["command"]
STDERR, ERROR, CHECKPOINT = _FILES["stderr"], _FILES["error"], _FILES["checkpoint"]
# What a worker hands back and a dependent reads; the driver writes the rest itself.
_OUTPUTS_SKIPPED = {SUMMARY, JOB, COMMAND, STDERR, ERROR}


def run(
    file: PathLike,
    executor: str = "local",
    *,
    runs: PathLike = "runs",
    jobs: int = 1,
    threads: Optional[int] = None,
    address: Optional[str] = None,
    progress: bool = True,
) -> ExperimentSummary:
    """Runs an experiment file; returns an :class:`pdt.results.ExperimentSummary`, ``pdt
    experiment --json``'s object (``run``: jobs done, finished earlier, failed, blocked;
    ``report``: the files ``pdt report`` wrote).

    ``executor="local"``: ``jobs`` at a time on this machine (``pdt experiment --jobs``).
    ``executor="ray"``: Ray tasks, on the cluster at ``address`` (``"auto"``, ``"ray://..."``), on
    the one this process already joined with ``ray.init``, or on a Ray started here.
    ``threads`` per job defaults to the file's, else an earlier run's, else (Ray) one or (local)
    the cores shared out among ``jobs``. A failed job raises ``pdt.PdtError`` after the others ran.
    """
    if executor == "local":
        return ExperimentSummary.from_dict(_run_local(file, runs, jobs, threads))
    if executor == "ray":
        return ExperimentSummary.from_dict(_run_ray(file, runs, threads, address, progress))
    raise ValueError(f"executor {executor!r}: \"local\" or \"ray\"")


# ---------------------------------------------------------------------------------------------
# Local: pdt experiment itself.


def _run_local(file: PathLike, runs: PathLike, jobs: int, threads: Optional[int]) -> Dict[str, Any]:
    return json.loads(_pdt.experiment_local(os.fspath(file), os.fspath(runs), jobs, threads))


# ---------------------------------------------------------------------------------------------
# Ray: the driver.


def _run_ray(file: PathLike, runs: PathLike, threads: Optional[int], address: Optional[str],
             progress: bool) -> Dict[str, Any]:
    try:
        import ray
    except ImportError:
        raise ImportError('the Ray executor needs Ray: pip install "pdt-py[ray]"') from None
    started = time.monotonic()
    plan = json.loads(_pdt.experiment_plan(os.fspath(file), os.fspath(runs), threads))
    root = Path(plan["root"])
    name = plan["experiment"]["name"]
    lock = open(root / "lock", "w")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        lock.close()
        raise _pdt.PdtError(
            f"{root}: another `pdt experiment` is running this experiment (its lock is held)") from None
    try:
        if not ray.is_initialized():
            ray.init(address=address, include_dashboard=False, log_to_driver=False)
        widest = max((n.get("Resources", {}).get("CPU", 0) for n in ray.nodes() if n.get("Alive")),
                     default=0)
        if widest < plan["threads"]:
            raise _pdt.PdtError(
                f"{name}: each job asks for {plan['threads']} CPUs and no Ray node has more than "
                f"{widest:g}; pass threads= (--threads) of at most {widest:g}")
        summary = _drive(ray, plan, progress)
    finally:
        lock.close()
    summary["seconds"] = time.monotonic() - started
    report = json.loads(_pdt.experiment_report(str(root)))
    line = (f"{name}: {summary['done']} jobs run, {summary['already_done']} finished earlier, "
            f"{len(summary['failed'])} failed, {len(summary['blocked'])} blocked, in "
            f"{summary['seconds']:.0f} s; table: {report['table_md']} ({report['jobs_scored']} of "
            f"{report['jobs_with_a_score']} scores)")
    if progress:
        print(line, file=sys.stderr)
    result = {"run": summary, "report": report, "message": line}
    if summary["failed"]:
        job, err = summary["failed"][0]
        raise _pdt.PdtError(f"{len(summary['failed'])} of {summary['total']} jobs failed (first: "
                            f"{job}: {err}); see {root}/JOB-ID/stderr.log")
    if summary["stopped"]:
        raise KeyboardInterrupt(f"{name}: stopped; run it again to go on")
    return result


def _drive(ray: Any, plan: Dict[str, Any], progress: bool) -> Dict[str, Any]:
    root = Path(plan["root"])
    jobs: List[Dict[str, Any]] = plan["jobs"]
    by_id = {j["id"]: j for j in jobs}
    task = ray.remote(_execute)
    datasets = {d["arg"]: d for d in plan["experiment"]["datasets"]}
    bundles: Dict[str, Any] = {}
    refs: Dict[str, Any] = {}
    outcome: Dict[str, str] = {}
    failed: List[List[str]] = []
    blocked: List[str] = []
    waiting: Dict[Any, str] = {}
    for node in jobs:
        jid = node["id"]
        if _pdt.job_finished(str(root / jid)):
            outcome[jid] = "already-done"
            refs[jid] = ray.put(_local_result(root, node))
            continue
        dataset, dataset_ref = None, None
        data = node["job"].get("data")
        if data is not None:
            d = datasets[data]
            build = f"build-{d['name'].replace('/', '-')}"
            if build in by_id:
                # Built by a job of this graph: its result carries the files.
                dataset = {"arg": data, "name": d["name"], "registry": True, "from": build}
            else:
                registry = not Path(data).is_dir()
                if data not in bundles:
                    src = Path(_pdt.datasets_dir()) / d["name"] if registry else Path(data)
                    bundles[data] = ray.put(_bundle(src, d["name"] if registry else src.name))
                dataset = {"arg": data, "name": d["name"], "registry": registry, "from": None}
                dataset_ref = bundles[data]
        spec = {
            "node": node,
            "root": str(root),
            "dataset": dataset,
            "resume": _resume_files(root, node),
        }
        deps = [refs[d] for d in node["deps"]]
        ref = task.options(num_cpus=plan["threads"], max_retries=0).remote(spec, dataset_ref, *deps)
        refs[jid] = ref
        waiting[ref] = jid
    total = len(jobs)
    already_done = len(outcome)
    done = 0
    if progress:
        print(f"{plan['experiment']['name']}: {total} jobs, {already_done} finished earlier; "
              f"{len(waiting)} as Ray tasks", file=sys.stderr)
    stopped = False
    try:
        while waiting:
            ready, _ = ray.wait(list(waiting), num_returns=1)
            ref = ready[0]
            jid = waiting.pop(ref)
            job = by_id[jid]
            try:
                result = ray.get(ref)
            except Exception as e:  # a worker that died, or a dependency that raised
                result = {"id": jid, "ok": False, "error": _one_line(e), "files": {}}
                if any(outcome.get(d) in ("failed", "blocked") for d in job["deps"]):
                    result["blocked"] = next(d for d in job["deps"] if outcome.get(d) in ("failed", "blocked"))
            state = _write_result(root, job, result, plan)
            outcome[jid] = state
            if state == "done":
                done += 1
            elif state == "blocked":
                blocked.append(jid)
            else:
                failed.append([jid, result.get("error", "")])
            if progress:
                secs = result.get("seconds", 0.0)
                detail = {"done": "", "blocked": f" by {result.get('blocked')}",
                          "failed": f": {result.get('error', '')}"}[state]
                print(f"{state:<7} {jid}{detail} ({secs:.0f} s)", file=sys.stderr)
            # Ray keeps an object while a pending task needs it; the driver's copy can go.
            refs[jid] = None
    except KeyboardInterrupt:
        stopped = True
        for ref in waiting:
            ray.cancel(ref, force=True)
    return {
        "root": str(root),
        "total": total,
        "already_done": already_done,
        "done": done,
        "failed": failed,
        "blocked": blocked,
        "stopped": stopped,
    }


def _job_files(job_dir: Path) -> Dict[str, bytes]:
    if not job_dir.is_dir():
        return {}
    return {p.name: p.read_bytes() for p in sorted(job_dir.iterdir())
            if p.is_file() and p.name not in _OUTPUTS_SKIPPED and not p.name.endswith(".partial")}


def _local_result(root: Path, job: Dict[str, Any]) -> Dict[str, Any]:
    """A job finished earlier, as its dependents receive it. (A build job finished earlier is
    never in the graph: its dataset is built, and sent as any built dataset is.)"""
    return {"id": job["id"], "ok": True, "files": _job_files(root / job["id"])}


def _resume_files(root: Path, node: Dict[str, Any]) -> Dict[str, bytes]:
    """An interrupted training job's checkpoint and run files, which it goes on from (an
    experiment's jobs resume when their checkpoint is there)."""
    files = _job_files(root / node["id"])
    return files if CHECKPOINT in files else {}


def _bundle(src: Path, name: str) -> Dict[str, Any]:
    """A dataset directory as bytes, keyed by its content (a node keeps one copy per key);
    ``name`` is where it goes under a datasets directory (``pdt/hopper-medium-v0``)."""
    if not (src / "manifest.json").is_file():
        raise _pdt.PdtError(f"{src}: not a pdt dataset directory (no manifest.json)")
    files = {str(p.relative_to(src)): p.read_bytes()
             for p in sorted(src.rglob("*")) if p.is_file() and not p.name.endswith(".partial")}
    h = hashlib.sha256()
    for rel, data in files.items():
        h.update(rel.encode() + b"\0" + hashlib.sha256(data).digest())
    return {"name": name, "key": h.hexdigest()[:16], "files": files}


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".partial")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _materialize(bundle: Dict[str, Any], parent: Path) -> Path:
    """``parent/NAME`` holding the bundle's files, written once under a temporary name."""
    dst = parent / bundle["name"]
    if (dst / "manifest.json").is_file():
        return dst
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dst.name}.", dir=dst.parent))
    for rel, data in bundle["files"].items():
        (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp / rel).write_bytes(data)
    try:
        os.rename(tmp, dst)
    except OSError:  # another task on this node got there first
        shutil.rmtree(tmp, ignore_errors=True)
    return dst


def _write_result(root: Path, node: Dict[str, Any], result: Dict[str, Any], plan: Dict[str, Any]) -> str:
    """Writes a job's files into runs/NAME/JOB-ID/ as the local executor would; its outcome."""
    if result.get("blocked"):
        return "blocked"
    job_dir = root / node["id"]
    job_dir.mkdir(parents=True, exist_ok=True)
    (job_dir / ERROR).unlink(missing_ok=True)
    _write_atomic(job_dir / JOB, json.dumps(node["job"], indent=2).encode())
    command = _pdt.job_command(str(root), node["id"], [sys.executable, "-m", "pdt", "job"])
    _write_atomic(job_dir / COMMAND, (command + "\n").encode())
    for fname, data in result.get("files", {}).items():
        _write_atomic(job_dir / fname, data)
    _write_atomic(job_dir / STDERR, result.get("stderr", b""))
    if result.get("dataset"):
        _materialize(result["dataset"], Path(_pdt.datasets_dir()))
    if result.get("ok"):
        _write_atomic(job_dir / SUMMARY, result["summary"])
        return "done"
    _write_atomic(job_dir / ERROR, (result.get("error", "failed") + "\n").encode())
    return "failed"


def _one_line(e: BaseException) -> str:
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    return lines[-1] if lines else type(e).__name__


# ---------------------------------------------------------------------------------------------
# Ray: one job on a worker.


def _last_line(text: str) -> str:
    """The local executor's error line: the last non-empty line, after a progress bar's \\r."""
    for line in reversed(text.splitlines()):
        line = line.rsplit("\r", 1)[-1].strip()
        if line:
            return line
    return ""


def _execute(spec: Dict[str, Any], dataset_bundle: Optional[Dict[str, Any]], *deps: Dict[str, Any]) -> Dict[str, Any]:
    """Runs one job as ``python -m pdt job JOB-ID/job.json`` in a temporary directory laid out
    as the experiment's; returns its files."""
    started = time.monotonic()
    node = spec["node"]
    jid = node["id"]
    job = dict(node["job"])
    for d in deps:
        if not d.get("ok"):
            return {"id": jid, "ok": False, "blocked": d["id"], "files": {}}
    cache = Path(tempfile.gettempdir()) / "pdt-ray" / "datasets"
    env = dict(os.environ)
    with tempfile.TemporaryDirectory(prefix="pdt-job-") as tmp:
        here = Path(tmp) / "run"
        here.mkdir()
        for d in deps:
            (here / d["id"]).mkdir(exist_ok=True)
            for fname, data in d.get("files", {}).items():
                (here / d["id"] / fname).write_bytes(data)
        job_dir = here / jid
        job_dir.mkdir(exist_ok=True)
        for fname, data in spec["resume"].items():
            (job_dir / fname).write_bytes(data)
        ds = spec["dataset"]
        if ds is not None:
            bundle = dataset_bundle
            if ds["from"] is not None:
                bundle = next(d for d in deps if d["id"] == ds["from"]).get("dataset")
            if bundle is not None:
                where = _materialize(bundle, cache / bundle["key"])
                if ds["registry"]:
                    env["PDT_DATASETS_DIR"] = str(cache / bundle["key"])
                else:
                    # The one field that names a directory outside the experiment's.
                    for key in ("data", "pool"):
                        if job.get(key) == ds["arg"]:
                            job[key] = str(where)
        built = None
        if job["job"] == "build":
            built = Path(tmp) / "datasets"
            env["PDT_DATASETS_DIR"] = str(built)
        (job_dir / JOB).write_text(json.dumps(job))
        proc = subprocess.run([sys.executable, "-m", "pdt", "job", str(Path(jid) / JOB)],
                              cwd=here, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, env=env)

        def back(data: bytes) -> bytes:
            # Paths in messages name the driver's directory, not this one.
            return data.replace(str(here).encode(), spec["root"].encode())

        summary = proc.stdout
        ok = proc.returncode == 0
        try:
            json.loads(summary)
        except ValueError:
            ok = False
        stderr = back(proc.stderr)
        result: Dict[str, Any] = {
            "id": jid,
            "ok": ok,
            "summary": summary,
            "stderr": stderr,
            "files": _job_files(job_dir),
            "seconds": time.monotonic() - started,
        }
        if not ok:
            err = _last_line(stderr.decode(errors="replace"))
            result["error"] = err or ("printed no JSON summary" if proc.returncode == 0
                                      else "exited without a message")
        if built is not None and ok:
            result["dataset"] = _bundle(built / job["dataset"], job["dataset"])
        return result


# ---------------------------------------------------------------------------------------------
# python -m pdt.experiment: its command line is pdt/_experiment_main.py.

if __name__ == "__main__":
    from pdt._experiment_main import main

    sys.exit(main())
