"""The documentation stays true (issue 27): README.md stays short, the docs' relative links lead
somewhere, every crate has its README, and the complete experiment file in docs/COMMANDS.md is
the one `pdt experiment --help` prints.

Links are read outside code (fenced blocks and inline code spans are dropped first). A link's
anchor (`FILE.md#heading`, `#heading`) must name a heading of its target, slugged as GitHub
does. A link that leaves the repository (the paper in `../shared/`) is not checked: a clone
need not have it.
"""

from __future__ import annotations

import difflib
import re
from pathlib import Path

import pytest

import pdtlib

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"
COMMANDS = ROOT / "docs" / "COMMANDS.md"
README_MAX_LINES = 400
# `pdt experiment --help` prints EXAMPLE (crates/pdt-lab/src/experiment.rs) after this line.
EXAMPLE_INTRO = "A complete experiment file (presets in experiments/):"

FENCE = re.compile(r"^(```|~~~)")
INLINE_CODE = re.compile(r"(`+)(?:(?!\1).)+?\1")
LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\[\]]*\])*\]\(\s*<?([^()\s<>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")
SCHEME = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.-]*:")


def crate_dirs() -> list[Path]:
    """Every crate: crates/*, the `pdt` binary's pdt-cli/ and the fuzzer's fuzz/."""
    crates = sorted(p.parent for p in (ROOT / "crates").glob("*/Cargo.toml"))
    return crates + [ROOT / "pdt-cli", ROOT / "fuzz"]


# The documents whose links are checked: the README, the pages split out of it, the crates'.
CHECKED = [README, COMMANDS, ROOT / "docs" / "PERFORMANCE.md", ROOT / "docs" / "FAULTS.md"] + [
    d / "README.md" for d in crate_dirs()
]


def prose_lines(text: str) -> list[str]:
    """The lines outside fenced code blocks, with inline code spans blanked."""
    out, fence = [], None
    for line in text.splitlines():
        m = FENCE.match(line.lstrip())
        if m:
            if fence is None:
                fence = m.group(1)
            elif m.group(1) == fence:
                fence = None
            out.append("")
            continue
        out.append("" if fence else INLINE_CODE.sub("code", line))
    return out


def slug(heading: str) -> str:
    """GitHub's anchor for a heading's text."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link's text only
    text = text.replace("`", "").strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    fence = None
    for line in path.read_text().splitlines():
        m = FENCE.match(line.lstrip())
        if m:
            fence = m.group(1) if fence is None else (None if m.group(1) == fence else fence)
            continue
        h = HEADING.match(line) if fence is None else None
        if h:
            base = slug(h.group(2))
            n = seen.get(base, 0)
            seen[base] = n + 1
            out.add(base if n == 0 else f"{base}-{n}")
    return out


def relative_links(path: Path) -> list[tuple[int, str]]:
    found = []
    for number, line in enumerate(prose_lines(path.read_text()), start=1):
        for m in LINK.finditer(line):
            target = m.group(1)
            if not SCHEME.match(target):
                found.append((number, target))
    return found


def broken_links(path: Path) -> list[str]:
    broken = []
    for number, target in relative_links(path):
        file_part, _, anchor = target.partition("#")
        dest = (path.parent / file_part).resolve() if file_part else path
        where = f"{path.relative_to(ROOT)}:{number}: {target}"
        if not dest.is_relative_to(ROOT):
            continue  # outside the repository (../shared/...): not the repository's to keep
        if not dest.exists():
            broken.append(f"{where} (no such file or directory)")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            broken.append(f"{where} (no heading #{anchor} in {dest.relative_to(ROOT)})")
    return broken


def test_readme_is_at_most_400_lines():
    n = len(README.read_text().splitlines())
    assert n <= README_MAX_LINES, (
        f"README.md has {n} lines (at most {README_MAX_LINES}): move detail into docs/ "
        f"(docs/COMMANDS.md, docs/PERFORMANCE.md, docs/FAULTS.md) and link it"
    )


@pytest.mark.parametrize("doc", CHECKED, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_leads_somewhere(doc):
    assert doc.is_file(), f"{doc.relative_to(ROOT)} is missing"
    broken = broken_links(doc)
    assert not broken, "broken relative links:\n" + "\n".join(broken)


def test_the_link_check_sees_links_and_skips_code(tmp_path):
    # The checker itself: a link in prose is seen, one in code is not, anchors are slugged.
    doc = tmp_path / "x.md"
    doc.write_text(
        "# A `pdt convert IN -o OUT` tour\n"
        "[ok](#a-pdt-convert-in--o-out-tour) [bad](missing.md) [web](https://example.org)\n"
        "`[code](nowhere.md)`\n```\n[fenced](nowhere.md)\n```\n"
    )
    assert [t for _, t in relative_links(doc)] == ["#a-pdt-convert-in--o-out-tour", "missing.md"]
    assert slug("`pdt train cql|cql-bc`: the TD-learning baselines") == (
        "pdt-train-cqlcql-bc-the-td-learning-baselines"
    )


def test_every_crate_has_a_readme_that_links_back_to_the_top_readme():
    missing, no_link_back, unlisted = [], [], []
    top = README.read_text()
    for crate in crate_dirs():
        readme = crate / "README.md"
        name = str(readme.relative_to(ROOT))
        if not readme.is_file():
            missing.append(name)
            continue
        targets = {(crate / t.partition("#")[0]).resolve() for _, t in relative_links(readme)}
        if README.resolve() not in targets:
            no_link_back.append(name)
        if f"]({name})" not in top:
            unlisted.append(name)
    assert not missing, f"crates without a README.md: {missing}"
    assert not no_link_back, f"crate READMEs without a link to the top README.md: {no_link_back}"
    assert not unlisted, f"crate READMEs missing from README.md's map of the docs: {unlisted}"


def toml_fences(text: str) -> list[str]:
    blocks, current = [], None
    for line in text.splitlines(keepends=True):
        if current is None:
            if line.rstrip() == "```toml":
                current = []
        elif line.rstrip() == "```":
            blocks.append("".join(current))
            current = None
        else:
            current.append(line)
    return blocks


def test_the_complete_experiment_file_is_the_one_the_help_prints(pdt, monkeypatch):
    # clap wraps help text to the terminal's width; a wide one keeps the file's lines whole.
    monkeypatch.setenv("COLUMNS", "1000")
    proc = pdtlib.check_ok(pdtlib.run_pdt(pdt, "experiment", "--help"))
    assert EXAMPLE_INTRO in proc.stdout, pdtlib.describe(proc)
    example = proc.stdout.split(EXAMPLE_INTRO, 1)[1].strip("\n") + "\n"
    assert example.startswith("# experiments/"), example[:200]
    fences = toml_fences(COMMANDS.read_text())
    if example in fences:
        return
    nearest = max(fences, key=lambda f: difflib.SequenceMatcher(None, f, example).ratio(), default="")
    diff = "".join(
        difflib.unified_diff(
            nearest.splitlines(keepends=True),
            example.splitlines(keepends=True),
            "docs/COMMANDS.md (nearest ```toml block)",
            "pdt experiment --help",
        )
    )
    pytest.fail(
        "docs/COMMANDS.md has no ```toml block equal to the experiment file that "
        f"`pdt experiment --help` prints (pdt_lab::experiment::EXAMPLE):\n{diff}"
    )
