"""The documentation's relative links (README.md, docs/*.md) point to files that exist in the repository."""

import re
import shutil
import subprocess
from pathlib import Path

import pytest

from rpod.common.paths import REPO_ROOT

DOCS = [REPO_ROOT / "README.md", REPO_ROOT / "c_runtime" / "README.md", *sorted((REPO_ROOT / "docs").glob("*.md"))]
_LINK = re.compile(r"!?\[[^\]\n]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_CODE = re.compile(r"```.*?```|`[^`\n]*`", re.S)


def relative_links(text: str) -> list[str]:
    """Targets of Markdown links and images outside code, without URLs, pure anchors or #fragments."""
    out = []
    for target in _LINK.findall(_CODE.sub("", text)):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I) or target.startswith("#"):
            continue
        out.append(target.split("#", 1)[0])
    return out


def broken_links(doc: Path, root: Path = REPO_ROOT) -> list[str]:
    """Links of `doc` whose target is missing, outside `root`, or ignored by git (a build output)."""
    bad = []
    for target in relative_links(doc.read_text(encoding="utf-8")):
        path = (doc.parent / target).resolve()
        if not path.is_relative_to(root.resolve()) or not path.exists():
            bad.append(target)
        elif (root / ".git").exists() and shutil.which("git") and subprocess.run(
                ["git", "-C", str(root), "check-ignore", "-q", str(path)]).returncode == 0:
            bad.append(target)
    return bad


def test_link_extraction():
    text = ("See [a](docs/a.md#x), ![fig](img/f.png \"title\"), [web](https://example.org), [top](#layout), "
            "`[not](code.md)` and\n```\n[nor](block.md)\n```\n[b](<c_runtime/README.md>)")
    assert relative_links(text) == ["docs/a.md", "img/f.png", "c_runtime/README.md"]


def test_broken_link_is_reported(tmp_path):
    (tmp_path / "there.md").write_text("x")
    doc = tmp_path / "README.md"
    doc.write_text("[ok](there.md) [gone](missing.md) [out](../elsewhere/DESIGN.md)")
    assert broken_links(doc, tmp_path) == ["missing.md", "../elsewhere/DESIGN.md"]


def test_there_is_an_architecture_document():
    assert REPO_ROOT / "docs" / "architecture.md" in DOCS
    assert "docs/architecture.md" in relative_links((REPO_ROOT / "README.md").read_text(encoding="utf-8"))


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(REPO_ROOT)))
def test_relative_links_resolve(doc):
    assert broken_links(doc) == []


# ------------------------------------------------------------------------------------------ the README as a manual
README = REPO_ROOT / "README.md"
README_MAX_LINES = 350
# Commands the README documents that a branch not merged yet adds; remove the entry once `rpod --help` has it.
PENDING_COMMANDS: dict[str, str] = {}
_COMMAND = re.compile(r"(?:^|[\s`(|;])rpod ([a-z][a-z0-9-]*)")


def rpod_commands() -> set[str]:
    """The subcommands `rpod --help` lists: the names indented under COMMAND."""
    import os
    import sys

    out = subprocess.run([sys.executable, "-m", "rpod", "--help"], capture_output=True, text=True, check=True,
                         env={**os.environ, "COLUMNS": "200"}).stdout
    listed = out.split("COMMAND\n", 2)[-1].split("\noptions:")[0]
    return set(re.findall(r"(?m)^    ([a-z][a-z0-9-]*)\s", listed))


def commands_in(text: str) -> set[str]:
    """Every `rpod NAME` the text's code (blocks and inline spans) runs or names, without `rpod.module` paths."""
    code = "\n".join(re.sub(r"#.*", "", c) for c in _CODE.findall(text))  # shell comments are prose
    return set(_COMMAND.findall(code))


def test_command_extraction():
    text = ("run `rpod mc --runs 3` or\n```sh\nrpod rta-cost --c-dir d   # installs rpod with\nrpod pil\n```\n"
            "see `rpod.sim.results`; a policy rpod did not train")
    assert commands_in(text) == {"mc", "rta-cost", "pil"}


def test_readme_is_a_manual_of_at_most_350_lines():
    assert len(README.read_text(encoding="utf-8").splitlines()) <= README_MAX_LINES


def test_every_command_the_readme_names_exists():
    known = rpod_commands()
    named = commands_in(README.read_text(encoding="utf-8"))
    assert named - known - set(PENDING_COMMANDS) == set()
    # a pending command that has landed must leave the list, and one that is listed must be documented
    landed = set(PENDING_COMMANDS) & known
    assert not landed, f"`rpod {', '.join(sorted(landed))}` exists now: remove it from PENDING_COMMANDS"
    assert set(PENDING_COMMANDS) <= named


def test_every_command_has_an_example_in_the_readme():
    text = README.read_text(encoding="utf-8")
    blocks = "\n".join(re.findall(r"```(?:sh|bash)\n(.*?)```", text, re.S))
    missing = {c for c in rpod_commands() if not re.search(rf"(?m)^\s*rpod {re.escape(c)}\b", blocks)}
    assert missing == set()


# ------------------------------------------------------------------------------------------ docs/results.md
MEASURED = REPO_ROOT / "docs" / "measured"
MODEL = REPO_ROOT / "models" / "apollo"


def test_results_page_is_what_the_renderer_makes_of_the_committed_json():
    from rpod.sim.results import BEGIN, END, README_BEGIN, README_END, load_sources, readme_table, render_block

    data = load_sources(MEASURED, MODEL)
    page = (REPO_ROOT / "docs" / "results.md").read_text(encoding="utf-8")
    assert page[page.index(BEGIN): page.index(END) + len(END)] + "\n" == render_block(data)
    readme = README.read_text(encoding="utf-8")
    assert readme[readme.index(README_BEGIN): readme.index(README_END) + len(README_END)] + "\n" == readme_table(data)


def test_make_measure_runs_every_command_the_results_page_names():
    """`make measure` regenerates every file of rpod.sim.results.SOURCES: its recipe is their commands (but
    `rpod ship`, which trains), each once, in an order where every file a command reads is written first."""
    import re

    from rpod.sim.results import SOURCES

    make = (REPO_ROOT / "Makefile").read_text(encoding="utf-8")
    recipe = re.search(r"^measure:.*\n((?:\t.*\n)+)", make, re.M).group(1)
    lines = [line.strip().replace("$(BIN)/rpod ", "rpod ") for line in recipe.splitlines()]
    assert lines[-1] == "$(MAKE) results"
    named = []
    for src in SOURCES:
        for command in src.command.split("; "):
            if not command.startswith("rpod ship") and command not in named:
                named.append(command)
    assert sorted(lines[:-1]) == sorted(named)
    assert lines.index("rpod pipeline --out build/") == 0  # writes build/apollo/policy.onnx and c/
    for reader in lines:
        for written in ("build/apollo/c16", "build/rta_c"):
            if f"--c-dir {written}" in reader:
                assert lines.index(reader) > min(i for i, w in enumerate(lines) if f"--out {written}" in w)


def test_readme_pil_rows_show_per_multiply_add_and_the_cycle_estimate_where_the_json_has_them():
    from rpod.sim.results import pil_cost

    t = {"instructions_per_call": {"median": 23821.0}, "instructions_per_multiply_add": 23821 / 18783,
         "cycles_estimate": {"cycles_per_call_estimate": 28540, "cpu": "cortex-m4"}}
    assert pil_cost(t) == "23,821 (1.27 per multiply-add; ~28,540 cycles, llvm-mca estimate)"
    t3 = {"instructions_per_call": {"median": 57706.0}, "instructions_per_multiply_add": 57706 / 18783,
          "cycles_estimate": None}
    assert pil_cost(t3) == "57,706 (3.07 per multiply-add)"
    assert pil_cost({"instructions_per_call": {"median": 57706.0}}) == "57,706"  # a pil.json from before


def test_results_renderer_names_the_command_of_a_missing_file(tmp_path):
    from rpod.sim.results import main

    out = tmp_path / "results.md"
    assert main(["--build", str(tmp_path / "empty"), "--model", str(MODEL), "--out", str(out)]) == 0
    text = out.read_text(encoding="utf-8")
    assert "`build/pil/pil.json` is missing. It is written by `rpod pil --target cortex-m7" in text
    assert "| testing range (seed 2026) | policy | 1000 / 1000 |" in text  # the model card's numbers, from its JSON
    # a hand-kept text around the markers survives a second rendering
    out.write_text("# mine\n\n" + text.split("\n", 2)[2] + "\nkept by hand\n")
    assert main(["--build", str(tmp_path / "empty"), "--model", str(MODEL), "--out", str(out)]) == 0
    again = out.read_text(encoding="utf-8")
    assert again.startswith("# mine\n") and again.endswith("kept by hand\n")


def test_results_renderer_refuses_a_file_that_is_not_json(tmp_path, capsys):
    from rpod.sim.results import main

    (tmp_path / "apollo").mkdir()
    (tmp_path / "apollo" / "sil.json").write_text("{not json")
    assert main(["--build", str(tmp_path), "--model", str(MODEL), "--out", str(tmp_path / "r.md")]) == 1
    assert "sil.json: not a JSON results file" in capsys.readouterr().err and not (tmp_path / "r.md").exists()


# ------------------------------------------------------------------------------------------ paths the docs name
_SOURCE_PATH = re.compile(r"`([\w./-]+/[\w.-]+\.(?:py|j2|c|h|toml|vnnlib))(?=[`\s:])")


def stale_paths(doc: Path, root: Path = REPO_ROOT) -> list[str]:
    """Source files a doc names in code spans (`dir/file.py`, `dir/x.j2`, ...) that exist neither from the
    repository root nor from the doc's folder: what a relayout leaves behind."""
    text = doc.read_text(encoding="utf-8")
    return [p for p in _SOURCE_PATH.findall(text) if not ((root / p).exists() or (doc.parent / p).exists())]


def test_stale_path_is_reported(tmp_path):
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "there.py").write_text("")
    doc = tmp_path / "doc.md"
    doc.write_text("`pkg/there.py` and `pkg/gone.py run` and `sil/verify_c.py`: and `there.py` alone")
    assert stale_paths(doc, tmp_path) == ["pkg/gone.py", "sil/verify_c.py"]


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(REPO_ROOT)))
def test_source_paths_the_docs_name_exist(doc):
    assert stale_paths(doc) == []


def test_results_numbers_agree_with_what_the_commands_computed_themselves():
    """The page's derived numbers against the values the commands wrote beside them (computed there, not by
    the renderer): the SIL's worst fraction of the tolerance, the pipeline's certificate summary."""
    import json

    from rpod.sim.results import load_sources, num, readme_table, render_block

    data = load_sources(MEASURED, MODEL)
    sil, pipe = data["sil"], data["pipeline"]
    worst = sil["open_loop_details"]["worst_fraction_of_tolerance"]
    assert f"| generated C vs Torch and ONNX Runtime, open loop | worst {num(worst)} of the tolerance |" \
        in readme_table(data)
    page = render_block(data)
    cn = pipe["certificate"]["C_minus_N_over_tolerance"]
    assert f"| certified \\|C − N\\| / tolerance, per output | {', '.join(num(v) for v in cn)} |" in page
    pil = json.loads((MEASURED / "pil" / "pil.json").read_text(encoding="utf-8"))
    for t in pil["targets"]:  # the command's own table and the page agree on the median count
        assert f"{num(t['instructions_per_call']['median'])} (max" in page
        assert f"{t['instructions_per_call']['median']:,.0f}" in pil["table_md"]
