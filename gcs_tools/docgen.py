"""Generated pages: every console script's command line, the vehicle's parameters, the result files.

``python -m gcs_tools.docgen --write`` writes ``docs/reference/cli.md`` (from the argparse parsers of
the console scripts that ``pyproject.toml`` declares), ``docs/reference/parameters.md`` (from
:data:`autopilot.params.SPECS`) and ``docs/results/index.md`` (a list of the result files under
``docs/results/``, each with the date and machine line it carries; ``make bench`` copies its tables
and plots there and reruns this); ``--check`` exits 1 and names the stale pages instead. The pages are a
pure function of the code: no dates, sorted where order is not the code's own, and argparse's help
formatted at a fixed width with colour off, so the same tree gives the same bytes on any terminal
(tests/test_docs.py regenerates them in memory and compares).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import math
import re
import sys
import tomllib
from pathlib import Path

from morph_core.environment import environment

ROOT = Path(__file__).resolve().parent.parent
CLI_PAGE = Path("docs/reference/cli.md")
PARAMS_PAGE = Path("docs/reference/parameters.md")
RESULTS_DIR = Path("docs/results")
RESULTS_PAGE = RESULTS_DIR / "index.md"
DATED = re.compile(r"\b\d{4}-\d{2}-\d{2}\b")
HELP_WIDTH = 100  # COLUMNS for argparse: the help text wraps the same on every terminal
REGENERATE = "python -m gcs_tools.docgen --write"


def console_scripts(pyproject: Path = ROOT / "pyproject.toml") -> dict[str, str]:
    """Script name -> ``module:function``, as ``[project.scripts]`` declares them, sorted by name."""
    with pyproject.open("rb") as f:
        scripts = tomllib.load(f)["project"]["scripts"]
    return dict(sorted(scripts.items()))


@contextlib.contextmanager
def _fixed_terminal(prog: str):
    """argparse reads the width from COLUMNS and the program name from argv[0]; pin both, colour off."""
    saved_argv0 = sys.argv[0] if sys.argv else None
    if sys.argv:
        sys.argv[0] = prog
    else:
        sys.argv.append(prog)
    try:
        with environment({"COLUMNS": str(HELP_WIDTH), "LINES": "50", "NO_COLOR": "1", "PYTHON_COLORS": "0"}):
            yield
    finally:
        if saved_argv0 is not None:
            sys.argv[0] = saved_argv0


def script_parser(prog: str, target: str) -> argparse.ArgumentParser:
    """The parser behind a console script: the ``_parser()`` beside its ``main`` (every script has one)."""
    module_name, _, _ = target.partition(":")
    module = importlib.import_module(module_name)
    factory = getattr(module, "_parser", None)
    if factory is None:
        raise RuntimeError(f"{prog}: {module_name} has no _parser() to document")
    with _fixed_terminal(prog):
        parser = factory()
    parser.prog = prog
    return parser


def _subcommands(parser: argparse.ArgumentParser) -> list[tuple[str, argparse.ArgumentParser]]:
    """(name, parser) of each subcommand, aliases left out, sorted by name."""
    found: dict[str, argparse.ArgumentParser] = {}
    for action in parser._actions:  # argparse has no public walk over subparsers
        if isinstance(action, argparse._SubParsersAction):
            seen: set[int] = set()
            for name, sub in action.choices.items():
                if id(sub) not in seen:
                    seen.add(id(sub))
                    found[name] = sub
    return sorted(found.items())


def _help_text(parser: argparse.ArgumentParser, prog: str) -> str:
    with _fixed_terminal(prog):
        text = parser.format_help()
    return "\n".join(line.rstrip() for line in text.strip("\n").splitlines())


def _anchor(title: str) -> str:
    return title.replace(" ", "-")


def _render_command(lines: list[str], path: str, parser: argparse.ArgumentParser, depth: int) -> None:
    subs = _subcommands(parser)
    lines += [f"{'#' * min(depth, 6)} `{path}` {{#{_anchor(path)}}}", ""]
    if subs:
        lines += [
            "Subcommands: " + ", ".join(f"[`{name}`](#{_anchor(f'{path} {name}')})" for name, _ in subs) + ".",
            "",
        ]
    lines += ["```text", _help_text(parser, path.split()[0]), "```", ""]
    for name, sub in subs:
        _render_command(lines, f"{path} {name}", sub, depth + 1)


def cli_page() -> str:
    """The CLI reference: every console script's ``--help``, then every subcommand's, depth first."""
    scripts = console_scripts()
    lines = [
        "# Command-line reference",
        "",
        "Generated from the argparse parsers of every console script; do not edit by hand: after "
        f"changing a command line, run `{REGENERATE}` (a test fails while this page is stale).",
        "",
        "Every command prints one line and exits 2 on bad input; `--version` and `--traceback` are "
        "accepted by each script.",
        "",
    ]
    lines += [f"- [`{prog}`](#{_anchor(prog)})" for prog in scripts] + [""]
    for prog, target in scripts.items():
        _render_command(lines, prog, script_parser(prog, target), 2)
    return "\n".join(lines).rstrip("\n") + "\n"


def _number(value: float) -> str:
    if math.isfinite(value) and value == int(value) and abs(value) < 1e6:
        return str(int(value))
    return f"{value:g}"


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def parameters_page() -> str:
    """The parameter reference from ``autopilot.params.SPECS``, one row per parameter, sorted by name."""
    from autopilot.params import INT32, SPECS

    lines = [
        "# Parameter reference",
        "",
        "Generated from `autopilot.params.SPECS`; do not edit by hand: after changing a parameter, run "
        f"`{REGENERATE}` (a test fails while this page is stale).",
        "",
        "Every parameter is read and set over MAVLink's parameter protocol (`morph-gcs params`, "
        "QGroundControl, MAVProxy) or given at start with `morph-autopilot --param NAME=VALUE`; values "
        "are SI. A set outside the range, or a non-finite one, is answered with the unchanged value and a "
        "STATUSTEXT saying why. Type `int` parameters travel as MAVLink INT32 (C-cast encoding), the "
        "others as REAL32. Parameters persist in `--state-dir`/`params.json`.",
        "",
        f"{len(SPECS)} parameters.",
        "",
        "| name | default | range | unit | type | description |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for spec in sorted(SPECS, key=lambda s: s.name):
        kind = "int" if spec.type == INT32 else "float"
        lines.append(
            f"| `{spec.name}` | {_number(spec.default)} | {_number(spec.minimum)} .. "
            f"{_number(spec.maximum)} | {_cell(spec.unit)} | {kind} | {_cell(spec.description)} |"
        )
    return "\n".join(lines) + "\n"


def _dated_line(path: Path) -> str:
    """The first line of a result file that carries a date (its run's date and machine), else a note."""
    for line in path.read_text(encoding="utf-8").splitlines():
        if DATED.search(line):
            return line.strip().lstrip("#").strip()
    return "(this file carries no date: rerun the command that wrote it)"


def results_page(root: Path | None = None) -> str:
    """The index of ``docs/results/``: per folder, its Markdown files with their dated line, then its plots."""
    base = (root or ROOT) / RESULTS_DIR
    lines = [
        "# Result files",
        "",
        "The Markdown tables and plots that the benchmark commands wrote, as committed. Each file carries "
        "the date and the machine of its run; numbers of one run are compared with numbers of the same "
        "run. `make bench` copies its tables and plots here (`bench/`, `campaign-quick/`) and regenerates "
        f"this list (`{REGENERATE}`); the commands that write the other files are named on the pages "
        "that discuss them ([Benchmarks](../benchmarks.md), [Performance](../performance.md)).",
        "",
    ]
    folders = sorted({p.parent for p in base.rglob("*") if p.suffix in (".md", ".png") and p != base / "index.md"})
    for folder in folders:
        rel = folder.relative_to(base).as_posix()
        lines += [f"## `{rel}/`" if rel != "." else "## Single files", ""]
        docs = sorted(p for p in folder.glob("*.md") if p != base / "index.md")
        for doc in docs:
            lines.append(
                f"- [`{doc.relative_to(base).as_posix()}`]({doc.relative_to(base).as_posix()}): "
                f"{_cell(_dated_line(doc))}"
            )
        plots = sorted(folder.glob("*.png"))
        if docs:
            lines.append("")
        for plot in plots:
            name = plot.relative_to(base).as_posix()
            run = (
                f"from the run of `{docs[0].relative_to(base).as_posix()}`: {_cell(_dated_line(docs[0]))}"
                if docs
                else "its run is not recorded here"
            )
            lines += [f"![{name}]({name})", "", f"*`{name}`, {run}.*", ""]
    if not folders:
        lines += ["No result files yet: `make bench` writes them.", ""]
    return "\n".join(lines).rstrip("\n") + "\n"


def pages(root: Path | None = None) -> dict[Path, str]:
    """Every generated page, relative to the repository root (``root``, default this tree), and its content."""
    return {CLI_PAGE: cli_page(), PARAMS_PAGE: parameters_page(), RESULTS_PAGE: results_page(root)}


def stale(root: Path | None = None) -> list[Path]:
    """The generated pages whose committed file differs from what the code generates now."""
    root = root or ROOT
    out = []
    for rel, text in pages(root).items():
        path = root / rel
        if not path.is_file() or path.read_text(encoding="utf-8") != text:
            out.append(rel)
    return out


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m gcs_tools.docgen", description=__doc__.split("\n\n")[0])
    mode = ap.add_mutually_exclusive_group(required=True)
    mode.add_argument("--write", action="store_true", help="write the generated pages into docs/reference/")
    mode.add_argument("--check", action="store_true", help="exit 1 if a committed page differs from the code")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.check:
        old = stale()
        for rel in old:
            print(f"docgen: {rel} is stale: run {REGENERATE}", file=sys.stderr)
        return 1 if old else 0
    for rel, text in pages(ROOT).items():
        path = ROOT / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8")
        print(f"wrote {rel}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
