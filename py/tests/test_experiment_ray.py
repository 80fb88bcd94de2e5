"""pdt.experiment: the smoke experiment on this machine and on a local Ray cluster, same table.

The local executor runs as ``python -m pdt experiment`` (the package's own command line); the
Ray one ships each typed job as a task on ``ray.init(num_cpus=2)``, whose workers send every file
back through the object store. One thread per job in both, so the jobs compute the same thing.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import ray

import pdt
import pdt.experiment

from conftest import REPO

SMOKE = REPO / "experiments" / "smoke.toml"
# smoke.toml's jobs: two datasets x two seeds x 12.
SMOKE_JOBS = 48
# No machine here reaches the internet; Ray's usage report would only time out.
os.environ["RAY_USAGE_STATS_ENABLED"] = "0"


@pytest.fixture(scope="module")
def cluster():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def local_run(tmp_path_factory) -> Path:
    runs = tmp_path_factory.mktemp("local")
    out = subprocess.run(
        [sys.executable, "-m", "pdt", "experiment", str(SMOKE), "--runs", str(runs), "--jobs", "2",
         "--threads", "1", "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, check=False)
    assert out.returncode == 0, out.stderr.decode()[-2000:]
    summary = json.loads(out.stdout)
    assert summary["run"]["done"] == summary["run"]["total"] == SMOKE_JOBS, summary
    return runs / "smoke"


def weights(ckpt: Path) -> str:
    out = subprocess.run([sys.executable, "-m", "pdt", "checkpoint", str(ckpt), "--json"],
                         stdout=subprocess.PIPE, check=True)
    info = json.loads(out.stdout)
    return info["weights_sha256"]


def logged(job_dir: Path) -> list:
    """metrics.jsonl without its clock readings."""
    def strip(x):
        if isinstance(x, dict):
            return {k: strip(v) for k, v in x.items() if k not in CLOCK}
        return x
    return [strip(json.loads(line)) for line in (job_dir / "metrics.jsonl").read_text().splitlines()]


CLOCK = {"steps_per_s", "wall_time", "env_steps_per_s", "seconds"}


def test_python_m_pdt_is_the_command_line():
    out = subprocess.run([sys.executable, "-m", "pdt", "--version"], stdout=subprocess.PIPE, check=True)
    assert out.stdout.decode().strip() == f"pdt {pdt.__version__}"
    bad = subprocess.run([sys.executable, "-m", "pdt", "experiment", "/nonexistent.toml"],
                         stderr=subprocess.PIPE, check=False)
    assert bad.returncode == 1
    lines = bad.stderr.decode().strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: /nonexistent.toml"), lines


def test_ray_gives_the_local_table(cluster, local_run, tmp_path):
    result = pdt.experiment.run(SMOKE, executor="ray", runs=tmp_path, progress=False)
    run = result["run"]
    assert (run["done"], run["already_done"], run["failed"], run["blocked"]) == (SMOKE_JOBS, 0, [], []), run
    here = tmp_path / "smoke"
    assert (here / "table.csv").read_text() == (local_run / "table.csv").read_text()
    assert (here / "table.md").read_text() == (local_run / "table.md").read_text()
    for png in ("fig2.png", "fig2.svg"):
        assert (here / png).stat().st_size > 0
    # The driver wrote every job's files, as the local executor does: the same weights (the
    # optimizer record's bytes differ from run to run, its values do not) and the same losses
    # and scores at every logged step.
    plan = json.loads((local_run / "plan.json").read_text())
    for job in plan["jobs"]:
        ours, theirs = here / job["id"], local_run / job["id"]
        assert json.loads((ours / "summary.json").read_text())
        # The typed job, and `cd runs/NAME && python -m pdt job JOB-ID/job.json`.
        assert json.loads((ours / "job.json").read_text()) == job["job"], job["id"]
        assert (ours / "command.txt").read_text().split()[-4:] == ["-m", "pdt", "job", f"{job['id']}/job.json"]
        if (theirs / "ckpt.mpk").exists():
            assert weights(ours / "ckpt.mpk") == weights(theirs / "ckpt.mpk"), job["id"]
            assert logged(ours) == logged(theirs), job["id"]
    # The workers' temporary directories never leak into what the driver keeps.
    for summary in here.glob("*/summary.json"):
        assert "pdt-job-" not in summary.read_text(), summary

    # Again: nothing to do, and it says so.
    again = pdt.experiment.run(SMOKE, executor="ray", runs=tmp_path, progress=False)
    assert (again["run"]["done"], again["run"]["already_done"]) == (0, SMOKE_JOBS), again["run"]


def test_ray_resumes_what_is_missing(cluster, local_run, tmp_path):
    # A run whose fine-tuning jobs are gone (a cluster that went down): the Ray executor sends the
    # finished pre-training's checkpoint to the jobs that need it and reruns only those.
    import shutil
    shutil.copytree(local_run, tmp_path / "smoke")
    gone = sorted(p for p in (tmp_path / "smoke").glob("pdt-*") if p.is_dir())
    assert gone
    for p in gone:
        shutil.rmtree(p)
    (tmp_path / "smoke" / "table.csv").unlink()
    result = pdt.experiment.run(SMOKE, executor="ray", runs=tmp_path, progress=False)
    assert result["run"]["done"] == len(gone), result["run"]
    assert (tmp_path / "smoke" / "table.csv").read_text() == (local_run / "table.csv").read_text()


def test_threads_beyond_every_node_are_refused(cluster, tmp_path):
    with pytest.raises(pdt.PdtError, match="no Ray node has more than 2"):
        pdt.experiment.run(SMOKE, executor="ray", runs=tmp_path, threads=3, progress=False)


def test_bad_executor_is_refused():
    with pytest.raises(ValueError, match="local"):
        pdt.experiment.run(SMOKE, executor="slurm")


def test_python_m_pdt_experiment_joins_a_cluster_by_address(cluster, local_run, tmp_path):
    import shutil
    shutil.copytree(local_run, tmp_path / "smoke")
    address = ray.get_runtime_context().gcs_address
    out = subprocess.run(
        [sys.executable, "-m", "pdt.experiment", str(SMOKE), "--runs", str(tmp_path), "--ray",
         address, "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, check=False)
    assert out.returncode == 0, out.stderr.decode()[-2000:]
    result = json.loads(out.stdout)
    assert (result["run"]["done"], result["run"]["already_done"]) == (0, SMOKE_JOBS), result["run"]
    assert f"{SMOKE_JOBS} finished earlier" in result["message"]
    bad = subprocess.run([sys.executable, "-m", "pdt.experiment", str(tmp_path / "nope.toml")],
                         stderr=subprocess.PIPE, check=False)
    assert bad.returncode == 1
    assert bad.stderr.decode().strip().splitlines()[-1].startswith("error: "), bad.stderr
