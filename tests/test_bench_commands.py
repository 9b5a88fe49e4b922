"""``morph-gcs bench``: one subcommand per benchmark, each with its own options; ``bench all`` is make bench's set."""

from __future__ import annotations

import json

import pytest

from gcs_tools import cli as gcs_cli
from gcs_tools.bench import commands


def _options(argv: list[str], capsys) -> set[str]:
    with pytest.raises(SystemExit):
        gcs_cli.main([*argv, "--help"])
    return {word.rstrip(",") for word in capsys.readouterr().out.split() if word.startswith("--")}


def test_each_benchmark_lists_only_its_own_options(capsys):
    common = {"--help", "--json", "--markdown"}
    for name, bench in commands.BENCHMARKS.items():
        own = {commands.OPTIONS[o][0][0] for o in bench.options}
        assert _options(["bench", name], capsys) - {"--help"} == own | common - {"--help"}, name
    assert "--datagrams" not in _options(["bench", "unknown"], capsys)
    every = {commands.OPTIONS[o][0][0] for name in commands.ALL for o in commands.BENCHMARKS[name].options}
    assert _options(["bench", "all"], capsys) >= every


def test_an_option_of_another_benchmark_is_refused(capsys):
    with pytest.raises(SystemExit) as exc:
        gcs_cli.main(["bench", "unknown", "--datagrams", "5"])
    assert exc.value.code == 2 and "unrecognized arguments: --datagrams" in capsys.readouterr().err


def test_bench_all_runs_what_make_bench_runs(tmp_path, monkeypatch, capsys):
    ran = []

    class Fake:
        ROWS = {"lqr_fixed_span": ("lqr_fixed_span", ())}

        def __init__(self, name):
            self.name = name

        def run(self, *args, **kw):
            ran.append((self.name, kw.get("plots"), args[1] if self.name == "paper" else None))
            return {"benchmark": self.name}

        def markdown(self, r):
            return f"table of {r['benchmark']}\n"

        def check_family(self, family):
            return family

    monkeypatch.setattr(commands, "_module", lambda name: Fake(name))
    out = tmp_path / "bench.json"
    assert gcs_cli.main(["bench", "all", "--json", str(out), "--plots", str(tmp_path / "plots")]) == 0
    assert [r[0] for r in ran] == [
        "plant",
        "autopilot",
        "learning",
        "reliability",
        "bus",
        "signing",
        "paper",
        "paper",
        "unknown",
        "mpc",
    ]
    assert ran[6][1:] == (tmp_path / "plots", "none") and ran[7][1:] == (None, "paper")  # both noise settings
    assert set(json.loads(out.read_text())) == {*commands.ALL, "paper_noise"}
    assert "adapt" not in commands.ALL and capsys.readouterr().out.count("table of") == 10
