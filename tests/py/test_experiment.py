"""`pdt experiment` and `pdt report`: experiments/smoke.toml runs every Table 1 method as a job
graph on the shipped pool; the report's cells are recomputed here from the per-job summaries
(mean and Student-t interval over seeds); a second run does nothing; an experiment killed
mid-way and run again ends with the table of an uninterrupted run; bad files are refused before
anything runs."""

from __future__ import annotations

import csv
import json
import math
import os
import re
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest

from pdtlib import check_ok, run_pdt
from test_bad_input import assert_clean_error

ROOT = Path(__file__).resolve().parents[2]
SMOKE = ROOT / "experiments" / "smoke.toml"
# smoke.toml's jobs: per dataset (hopper, kitchen) and seed, pre-training, pdt x 2, pdt-joint x 2,
# dt x 2, bc, cql x 2, cql-bc x 2.
SMOKE_JOBS = 2 * 2 * 12
# Student t's 0.975 quantiles, df 1..5.
T975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571}


def experiment(pdt, *args, timeout=600):
    return run_pdt(pdt, "experiment", *args, timeout=timeout)


@pytest.fixture(scope="module")
def smoke(pdt, tmp_path_factory):
    runs = tmp_path_factory.mktemp("runs")
    t = time.time()
    proc = check_ok(experiment(pdt, SMOKE, "--runs", runs, "--jobs", "2", "--json"))
    return runs / "smoke", json.loads(proc.stdout), time.time() - t


def label_name(labels) -> str:
    """A cell's labels (10, "all", None for BC's pool) as the report's table names them."""
    return "pool" if labels is None else ("full" if labels == "all" else str(labels))


def cell_values(root: Path):
    """(dataset, method, labels) -> [(d4rl, dataset-normalized)], from each job's summary."""
    plan = json.loads((root / "plan.json").read_text())
    best = {}
    for d in plan["experiment"]["datasets"]:
        best[d["name"]] = json.loads((Path(d["arg"]) / "manifest.json").read_text())["return"]["max"]
    cells = {}
    for job in plan["jobs"]:
        cell = job["cell"]
        if cell is None:
            continue
        s = json.loads((root / job["id"] / "summary.json").read_text())
        score = s.get("score", s)
        dn = score["dataset_normalized_mean"]
        if dn is None:  # BC: reward-free, normalized by the dataset's best return
            dn = score["return_mean"] / best[cell["dataset"]]
        labels = label_name(cell["labels"])
        cells.setdefault((cell["dataset"], cell["method"], labels), []).append(
            (score["d4rl_normalized_mean"], dn))
    return cells


def mean_ci(xs):
    m = sum(xs) / len(xs)
    if len(xs) < 2:
        return m, None
    sd = math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1))
    return m, T975[len(xs) - 1] * sd / math.sqrt(len(xs))


def test_smoke_runs_every_method_and_the_report_is_the_summaries(smoke):
    root, out, seconds = smoke
    run = out["run"]
    assert run["total"] == SMOKE_JOBS and run["done"] == run["total"], run
    assert not run["failed"] and not run["blocked"], run
    assert seconds < 180, seconds
    for job in json.loads((root / "plan.json").read_text())["jobs"]:
        d = root / job["id"]
        # The typed job, and the command line that runs it again from the experiment's root.
        assert json.loads((d / "job.json").read_text()) == job["job"], job["id"]
        assert (d / "command.txt").read_text().split()[-2:] == ["job", f"{job['id']}/job.json"]
        assert not (d / "summary.json.partial").exists()
        assert job["job"]["job"] in ("pretrain", "finetune", "dt", "bc", "cql", "cql-bc"), job
        assert (d / "ckpt.mpk").is_file() and (d / "metrics.jsonl").is_file(), job["id"]
        if job["cell"] is not None:
            # One protocol for every method, BC included: E epochs, the last five scored.
            s = json.loads((d / "summary.json").read_text())
            assert s["score"]["epochs_averaged"] == 2, (job["id"], s["score"])
    cells = cell_values(root)
    rows = list(csv.DictReader((root / "table.csv").open()))
    # Per dataset: five labelled methods x 2 sizes, BC once.
    assert len(rows) == len(cells) == 2 * (2 * 5 + 1)
    for r in rows:
        vals = cells[(r["dataset"], r["method"], r["labels"])]
        assert int(r["seeds"]) == len(vals) == 2
        for col, k in (("d4rl_normalized", 0), ("dataset_normalized", 1)):
            m, ci = mean_ci([v[k] for v in vals])
            assert float(r[f"{col}_mean"]) == pytest.approx(m, abs=1e-6), (r, col)
            assert float(r[f"{col}_ci95"]) == pytest.approx(ci, abs=1e-6), (r, col)
    md = (root / "table.md").read_text()
    # Named for what they are: the default is not the paper's Eq. 2, and says so.
    assert ("| dataset | PDT (stop-gradient RTG head) 10 | PDT (stop-gradient RTG head) 25 "
            "| PDT, Eq. 2 (joint gradient, w 0.001) 10 | PDT, Eq. 2 (joint gradient, w 0.001) 25 | DT 10 | DT 25 "
            "| BC (pool) |") in md, md
    assert md.count("**") >= 2  # a best method at each label size


def test_figures_2_and_4_are_drawn_as_png_and_svg(smoke):
    from xml.etree import ElementTree

    from PIL import Image

    root, out, _ = smoke
    # Figure 2's lines, and the same aggregates as Figure 4's bars.
    for figure in ("fig2", "bars"):
        with Image.open(out["report"][f"{figure}_png"]) as im:
            im.load()
            assert im.size == (900, 600)
            # Marks of several colours on the white page, not a blank image.
            assert len(im.convert("RGB").getcolors(maxcolors=1 << 20)) > 10
        svg = ElementTree.parse(out["report"][f"{figure}_svg"]).getroot()
        assert svg.tag.endswith("svg")
        texts = {(t.text or "").strip() for t in svg.iter() if t.tag.endswith("text")}
        assert {"PDT (stop-gradient RTG head)", "PDT, Eq. 2 (joint gradient, w 0.001)", "DT", "BC", "CQL",
                "CQL+BC", "10", "25", "labelled trajectories"} <= texts, texts
    assert not list(root.glob("*.partial*"))
    # A learning-curve figure per training job.
    curves = sorted((root / "curves").glob("*.png"))
    assert out["report"]["curves"] == len(curves) == SMOKE_JOBS, curves
    with Image.open(root / "curves" / "pdt-hopper-medium-replay-l10-s0.png") as im:
        im.load()
        assert im.size == (1000, 380)
    # The plateau rule's line for every curve with evaluations; smoke's 2 epochs make no window.
    plateau = (root / "plateau.md").read_text()
    assert out["report"]["plateau_md"] == str(root / "plateau.md")
    assert out["report"]["still_rising"] == []
    assert "| pdt-hopper-medium-replay-l10-s0 | | no full window |" in plateau, plateau
    # Paired tests over smoke's two datasets x two seeds: every PDT against every baseline it ran
    # beside.
    paired = (root / "paired.md").read_text()
    assert out["report"]["paired_md"] == str(root / "paired.md")
    got = {(c["a"], c["b"], c["labels"]) for c in out["report"]["paired"]}
    want = {(a, b, l) for a in ("pdt", "pdt-joint") for b in ("dt", "bc", "cql-bc") for l in ("10", "25")}
    assert got == want | {("pdt", "pdt-joint", "10"), ("pdt", "pdt-joint", "25")}, got
    for c in out["report"]["paired"]:
        assert c["pairs"] == 4, c
        assert f"| {c['labels']} | {c['a']} vs {c['b']} | 4 |" in paired, paired


def test_the_publish_script_copies_the_report_and_each_jobs_result(pdt, smoke, tmp_path):
    root, _, _ = smoke
    script = Path(__file__).resolve().parents[2] / "scripts" / "publish_results.py"
    out = tmp_path / "published"
    import sys

    proc = subprocess.run([sys.executable, script, root, "--out", out, "--pdt", pdt, "--all-curves"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    for name in ("table.md", "table.csv", "paired.md", "plateau.md", "fig2.png", "bars.svg"):
        assert (out / name).read_bytes() == (root / name).read_bytes(), name
    assert len(list((out / "curves").glob("*.png"))) == len(list((root / "curves").glob("*.png")))
    plan = json.loads((root / "plan.json").read_text())
    raw = sorted(p.stem for p in (out / "raw").glob("*.json"))
    assert raw == sorted(j["id"] for j in plan["jobs"]), raw
    rows = list(csv.DictReader((out / "raw" / "scores.csv").open()))
    assert len(rows) == sum(j["cell"] is not None for j in plan["jobs"]) == 2 * 22
    for r in rows:
        s = json.loads((root / r["job"] / "summary.json").read_text())
        assert float(r["d4rl_normalized"]) == pytest.approx(s["score"]["d4rl_normalized_mean"], abs=1e-3)
        one = json.loads((out / "raw" / f"{r['job']}.json").read_text())
        assert [e["d4rl_normalized_mean"] for e in one["epochs"]] == [
            e["d4rl_normalized_mean"] for e in s["epochs"]]
    assert not list(out.rglob("*.partial"))
    status = json.loads((out / "status.json").read_text())
    assert status["finished"] == status["jobs"] == len(plan["jobs"]), status
    check_results_page(out, tmp_path / "page.md")

    # On a fresh machine the published jobs go back into runs/ and the experiment goes on from
    # there: all restored, nothing runs and the report is the original one.
    restore = Path(__file__).resolve().parents[2] / "scripts" / "restore_results.py"
    fresh = tmp_path / "fresh"

    def restored(src):
        proc = subprocess.run([sys.executable, restore, SMOKE, "--from", src, "--runs", fresh,
                               "--jobs", "2", "--pdt", pdt], capture_output=True, text=True,
                              timeout=120)
        assert proc.returncode == 0, proc.stderr
        return proc.stderr

    assert f"restored {len(plan['jobs'])} of {len(plan['jobs'])}" in restored(out)
    # Each job keeps the machine it ran on (exact floats depend on the CPU's SIMD width).
    first = plan["jobs"][0]["id"]
    ran_on = json.loads((out / "raw" / f"{first}.json").read_text())["machine"]
    assert ran_on["cores"] >= 1 and isinstance(ran_on["avx512f"], bool), ran_on
    assert json.loads((fresh / "smoke" / first / "machine.json").read_text()) == ran_on
    run = check_ok(experiment(pdt, SMOKE, "--runs", fresh, "--jobs", "2", "--json"))
    said = json.loads(run.stdout)["message"]
    assert f"all {len(plan['jobs'])} jobs finished earlier; nothing to do" in said, said
    for name in ("table.md", "plateau.md", "paired.md"):
        assert (fresh / "smoke" / name).read_text() == (root / name).read_text(), name
    # Published again from the fresh machine, a restored job keeps the time it finished at on the
    # first one, and one the first publication did not date stays undated: its summary's mtime
    # here is the restore's, which would stretch the grid's wall time.
    again = tmp_path / "again"
    shutil.copytree(out, again)
    undated = plan["jobs"][1]["id"]
    one = json.loads((again / "raw" / f"{undated}.json").read_text())
    del one["finished_at"]
    (again / "raw" / f"{undated}.json").write_text(json.dumps(one, indent=1) + "\n")
    proc = subprocess.run([sys.executable, script, fresh / "smoke", "--out", again, "--pdt", pdt],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    for j in plan["jobs"]:
        was = json.loads((out / "raw" / f"{j['id']}.json").read_text())
        now = json.loads((again / "raw" / f"{j['id']}.json").read_text())
        assert now.get("finished_at") == (None if j["id"] == undated else was["finished_at"]), j
        assert now["machine"] == was["machine"], j["id"]
    # A fine-tuning not published: its pre-training (whose checkpoint is not published) runs
    # again, and the rest of what it trained is restored.
    finetune = next(j for j in plan["jobs"] if j["job"]["job"] == "finetune")
    pre = finetune["deps"][0]
    for f in (out / "resume").glob(f"{finetune['id']}.*"):
        f.unlink()
    shutil.rmtree(fresh)
    restored(out)
    listed = check_ok(experiment(pdt, SMOKE, "--runs", fresh, "--jobs", "2", "--dry-run")).stdout
    for j in plan["jobs"]:
        waiting = j["id"] in (pre, finetune["id"])
        assert f"{j['id']} [{'to run' if waiting else 'done'}]" in listed, (j["id"], listed)


def check_results_page(published: Path, page: Path, marked: bool = False):
    """scripts/results_page.py: every cell of table.csv in Table 1's layout with its CI and the
    paper's number, the still-rising seeds counted from plateau.md, the hand-written findings
    kept when the page is rebuilt."""
    import sys

    script = ROOT / "scripts" / "results_page.py"

    def build():
        proc = subprocess.run([sys.executable, script, published, "--out", page],
                              capture_output=True, text=True, timeout=60)
        assert proc.returncode == 0, proc.stderr

    build()
    text = page.read_text()
    assert "All " in text and "Running:" not in text, text[:400]
    # The grid's wall time: the union of the jobs' spans, which end at their finished_at.
    m = re.search(r"the grid has run for ([0-9.]+) hours of wall time", text)
    spans = [json.loads(p.read_text()) for p in (published / "raw").glob("*.json")]
    assert m and all(j["finished_at"] for j in spans), text[:600]
    longest = max(j["wall_time"] for j in spans if j.get("wall_time")) / 3600
    assert longest - 0.05 <= float(m.group(1)) <= sum(j.get("wall_time") or 0 for j in spans) / 3600 + 0.05
    rows = {}
    for line in text.split("## D4RL-normalized")[0].splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 8 and cells[1] in ("10", "25", "full"):
            rows[(cells[0], cells[1])] = cells[2:]
    methods = ["pdt", "pdt-joint", "dt", "bc", "cql", "cql-bc"]
    verdicts = {}
    for line in (published / "plateau.md").read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) > 3 and line.startswith("| ") and cells[0] != "job":
            verdicts[cells[0]] = cells[2]

    def cell_of(job):
        c = json.loads((published / "raw" / f"{job}.json").read_text())["cell"] or {}
        if not c:
            return None
        return c["dataset"], c["method"], label_name(c["labels"])

    seen = 0
    for r in csv.DictReader((published / "table.csv").open()):
        if not r["dataset_normalized_mean"]:
            continue
        labels = ["10", "25", "full"] if r["labels"] == "pool" else [r["labels"]]
        for lab in labels:
            if (r["dataset"], lab) not in rows:
                continue
            cell = rows[(r["dataset"], lab)][methods.index(r["method"])]
            want = f"{float(r['dataset_normalized_mean']):.2f}"
            if r["dataset_normalized_ci95"]:
                want += f" ± {float(r['dataset_normalized_ci95']):.2f}"
            assert cell.startswith(want), (r, cell)
            if r["paper"]:
                assert f"[{float(r['paper']):.2f}]" in cell, (r, cell)
            jobs = [j for j in verdicts if cell_of(j) == (r["dataset"], r["method"], r["labels"])]
            rising = sum(verdicts[j] == "still rising" for j in jobs)
            assert (f"↑{rising}/{len(jobs)}" in cell) == (rising > 0), (r, cell, jobs)
            seen += 1
    assert seen >= 20 and verdicts, rows
    if marked:
        assert "↑" in text
        return
    # The findings are written by hand and survive a rebuild.
    page.write_text(text.replace("(Written by hand", "PDT wins on hopper. (Written by hand"))
    build()
    assert "PDT wins on hopper." in page.read_text()
    # A job the plateau rule calls still rising marks its cell (smoke's short curves have none).
    copy = page.parent / "marked"
    shutil.copytree(published, copy)
    plateau = (copy / "plateau.md").read_text()
    job = next(j for j, v in verdicts.items() if v != "still rising" and cell_of(j)[1] != "bc")
    row = next(line for line in plateau.splitlines() if line.startswith(f"| {job} |"))
    (copy / "plateau.md").write_text(
        plateau.replace(row, row.replace(f"| {verdicts[job]} |", "| still rising |")))
    check_results_page(copy, page.parent / "marked.md", marked=True)


def test_every_preset_is_a_valid_experiment(pdt, tmp_path):
    """The paper-budget presets and cpu-small plan without running: Table 1's grid is 10
    datasets x 3 seeds x (pre-training, BC, 3 label sizes x 5 methods)."""
    counts = {}
    for f in sorted((ROOT / "experiments").glob("*.toml")):
        proc = check_ok(experiment(pdt, f, "--runs", tmp_path, "--dry-run", "--json"))
        jobs = json.loads(proc.stdout)
        counts[f.stem] = sum(j["job"]["job"] != "build" for j in jobs)
        assert not (tmp_path / f.stem).exists(), "a dry run wrote nothing"
    # Per dataset and seed: pre-training, BC, and five labelled methods at each label size.
    assert counts["table1"] == 10 * 3 * (1 + 1 + 3 * 5), counts
    assert counts["cpu-table1"] == 10 * 3 * (1 + 1 + 3 * 5), counts
    assert counts["cpu-kitchen"] == 3 * (1 + 1 + 2 * 4), counts
    assert counts["cpu-small"] == 9 * 2 * (1 + 1 + 3 * 5), counts
    assert counts["table2-mask"] == 3 * 3 * (2 + 3 * 2), counts
    assert counts["maze2d-rtg-head"] == 3 * (1 + 4 * 4), counts
    assert counts["fig4-freeze"] == 6 * 3 * (1 + 3 * 3), counts
    assert counts["budget-study"] == 3 * (1 + 1 + 2 * 5), counts
    # A registry dataset not built yet is built first, by the registry's own command.
    env = {**os.environ, "PDT_DATASETS_DIR": str(tmp_path / "empty")}
    proc = subprocess.run([str(pdt), "experiment", str(ROOT / "experiments" / "maze2d-rtg-head.toml"),
                           "--runs", str(tmp_path), "--dry-run", "--json"],
                          capture_output=True, text=True, env=env, timeout=60)
    jobs = check_ok(proc) and json.loads(proc.stdout)
    assert (jobs[0]["job"]["job"], jobs[0]["job"]["dataset"]) == ("build", "pdt/maze2d-large-v0")
    assert all(j["deps"] == [jobs[0]["id"]] for j in jobs[1:] if j["job"]["job"] != "finetune")


def test_a_second_run_does_nothing_and_says_so(pdt, smoke):
    root, _, _ = smoke
    before = {p: p.stat().st_mtime_ns for p in root.rglob("summary.json")}
    proc = check_ok(experiment(pdt, SMOKE, "--runs", root.parent))
    assert "nothing to do" in proc.stdout, proc.stdout
    assert {p: p.stat().st_mtime_ns for p in root.rglob("summary.json")} == before


def test_killed_mid_way_and_run_again_gives_the_uninterrupted_table(pdt, smoke, tmp_path):
    whole, _, _ = smoke
    runs = tmp_path / "runs"
    cmd = [str(pdt), "experiment", str(SMOKE), "--runs", str(runs), "--jobs", "2"]
    # A process group of its own, killed whole, as a terminal's Ctrl-C or a lost machine would.
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    first = runs / "smoke" / "pretrain-hopper-medium-replay-s0" / "summary.json"
    deadline = time.time() + 120
    while not first.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.02)
    time.sleep(0.3)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done = len(list((runs / "smoke").rglob("summary.json")))
    assert 0 < done < SMOKE_JOBS, done
    check_ok(experiment(pdt, SMOKE, "--runs", runs, "--jobs", "2"))
    assert (runs / "smoke" / "table.csv").read_text() == (whole / "table.csv").read_text()


def test_sigterm_stops_the_jobs_and_running_again_gives_the_uninterrupted_table(pdt, smoke, tmp_path):
    """A SIGTERM to the experiment alone (not its process group): it passes the signal on, each
    running job saves its checkpoint, the experiment says so in one line and exits 143."""
    whole, _, _ = smoke
    runs = tmp_path / "runs"
    cmd = [str(pdt), "experiment", str(SMOKE), "--runs", str(runs), "--jobs", "2"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    first = runs / "smoke" / "pretrain-hopper-medium-replay-s0" / "summary.json"
    deadline = time.time() + 120
    while not first.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGTERM)
    _, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 143, stderr
    last = stderr.strip().splitlines()[-1]
    assert last.startswith("error: stopped with ") and "resumes" in last, stderr
    done = len(list((runs / "smoke").rglob("summary.json")))
    assert 0 < done < SMOKE_JOBS, done
    assert not list((runs / "smoke").rglob("error.txt")), "a stopped job is not a failed one"
    check_ok(experiment(pdt, SMOKE, "--runs", runs, "--jobs", "2"))
    assert (runs / "smoke" / "table.csv").read_text() == (whole / "table.csv").read_text()


def test_bad_experiment_files_are_refused_before_anything_runs(pdt, tmp_path):
    def refused(text, *needles):
        f = tmp_path / "x.toml"
        f.write_text(text)
        proc = experiment(pdt, f, "--runs", tmp_path / "runs")
        assert_clean_error(proc, str(f), *needles)
        assert not (tmp_path / "runs").exists()

    data = f'datasets = ["{ROOT / "datasets" / "hopper-medium-replay"}"]\n'
    refused(data + 'methods = ["pdt", "td3"]', "unknown method `td3`", "cql-bc")
    refused(data + 'methods = ["pdt"]\nepochz = 3', "unknown field `epochz`")
    refused(data + 'methods = ["pdt"]\n[budget]\nepochs = "ten"', "epochs")
    refused('datasets = ["pdt/hopper-medium-v9"]\nmethods = ["pdt"]', "pdt/hopper-medium-v0",
            "pdt/maze2d-large-v0")
    refused('datasets = ["hopper-medium-v2"]\nmethods = ["pdt"]', "D4RL", "pdt/hopper-medium-v0")
    # A label size is pdt-data's Subset, refused in its words wherever one is read.
    refused(data + 'methods = ["pdt"]\nlabels = [0]', "invalid subset '0'", "positive number", "labels = [0]")
    assert_clean_error(run_pdt(pdt, "report", tmp_path), "no plan.json")


def test_the_results_pages_late_trend_is_the_fitted_rise_over_the_last_five_epochs():
    import importlib.util

    spec = importlib.util.spec_from_file_location("results_page", ROOT / "scripts" / "results_page.py")
    page = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(page)

    def job(*scores):
        return {"epochs": [{"d4rl_normalized_mean": s} for s in scores]}

    # Only the last five epochs count: an early climb then level reads as flat.
    assert page.late_trend(job(0, 10, 20, 30, 30, 30, 30, 30, 30)) == pytest.approx(0.0)
    assert page.late_trend(job(9, 9, 0, 1, 2, 3, 4)) == pytest.approx(4.0)
    assert page.late_trend(job(5, 4, 3, 2, 1)) == pytest.approx(-4.0)
    assert page.late_trend(job(1, 2, 3, 4)) is None
