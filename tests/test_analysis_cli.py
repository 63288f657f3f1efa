"""`sdo-report` via subprocess: JSON keys, table output, bad files, report dispatch."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

from test_analysis_synth import synth_tables

KEYS = ["n", "mean_baseline", "mean_treatment", "mean_diff", "sd_diff", "dz", "t_statistic", "t_pvalue",
        "ci_low", "ci_high", "wilcoxon_statistic", "wilcoxon_pvalue", "wilcoxon_method", "n_positive",
        "mean_relative_diff_pct"]
TABLE5 = "seed,baseline,sdo\n0,16.3528,16.8431\n1,16.5289,17.2013\n2,16.4688,16.6404\n3,16.4242,17.3709\n4,16.4235,16.5400\n"


def cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "sdo.orchestrate.report_cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, timeout=120)


@pytest.fixture(scope="module")
def csv_file(tmp_path_factory):
    p = tmp_path_factory.mktemp("cli") / "t5.csv"
    p.write_text(TABLE5)
    return p


def test_paired_json(csv_file):
    r = cli("paired", csv_file, "--json", "--n-boot", "1000")
    assert r.returncode == 0, r.stderr
    lines = r.stdout.strip().splitlines()
    assert len(lines) == 1
    d = json.loads(lines[0])
    for k in KEYS:
        assert k in d, k
    assert d["n"] == 5 and d["n_positive"] == 5 and d["wilcoxon_method"] == "exact"
    assert d["t_pvalue"] == pytest.approx(0.0366, abs=5e-5)
    assert d["wilcoxon_pvalue"] == pytest.approx(0.0625)
    assert d["seeds"] == ["0", "1", "2", "3", "4"]


def test_console_script(csv_file):
    exe = Path(sys.executable).with_name("sdo-report")
    if not exe.exists():
        pytest.skip("sdo-report console script not installed in this environment")
    r = subprocess.run([str(exe), "paired", str(csv_file), "--json", "--n-boot", "200"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["n_positive"] == 5


def test_paired_table_and_columns(csv_file, tmp_path):
    r = cli("paired", csv_file, "--n-boot", "500")
    assert r.returncode == 0, r.stderr
    out = r.stdout
    assert "mean   16.4396  16.9191     +0.4795     +2.917%" in out
    assert "Wilcoxon W, p" in out and "0.0625 (exact)" in out and "paired t p" in out
    other = tmp_path / "o.csv"
    other.write_text("ppo,sdo_run\n1.0,1.5\n2.0,2.1\n3.0,3.9\n")
    r = cli("paired", other, "--baseline", "ppo", "--treatment", "sdo_run", "--json", "--n-boot", "300")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["n"] == 3


@pytest.mark.parametrize(
    "content, expect",
    [
        (None, "no such file"),
        ("seed,baseline,other\n0,1,2\n1,2,3\n", "no column 'sdo'; columns are: seed, baseline, other"),
        ("seed,baseline,sdo\n0,1,2\n1,2,\n2,3,4\n", "row 2 (line 3, seed 1): 'sdo' is empty/NaN"),
        ("seed,baseline,sdo\n0,1,2\n1,NaN,3\n", "row 2 (line 3, seed 1): 'baseline' is empty/NaN"),
        ("seed,baseline,sdo\n0,1,2\n", "1 pair(s)"),
        ("seed,baseline,sdo\n0,1,2\n1,abc,3\n", "'baseline' value 'abc' is not a number"),
        ("", "empty file"),
        ("seed,baseline,sdo\n0,1,2\n0,2,3\n", "seed 0 appears more than once"),
    ],
)
def test_paired_bad_files(tmp_path, content, expect):
    p = tmp_path / "bad.csv"
    if content is not None:
        p.write_text(content)
    r = cli("paired", p, "--json")
    assert r.returncode == 2
    assert r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith(f"{p}: ") and expect in lines[0], lines[0]
    assert "Traceback" not in r.stderr


def test_report_bad_spec_exits_2(tmp_path):
    spec = tmp_path / "study.yaml"
    spec.write_text("name: x\n")
    r = cli(spec)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "study.yaml: study: Field required" in lines[0] and "Traceback" not in r.stderr
    r = cli(tmp_path / "nope.yaml")
    assert r.returncode == 2 and "no such file" in r.stderr
    r = cli()
    assert r.returncode == 2 and "exactly one of" in r.stderr


def test_report_from_tables_dir(tmp_path):
    st = synth_tables(0)
    src = tmp_path / "mystudy"
    src.mkdir()
    runs = st.runs[st.runs.kind == "formal"]
    runs.to_csv(src / "runs.csv", index=False)
    out = tmp_path / "out"
    r = cli("--tables", src, "--out", out, "--n-boot", "300")
    assert r.returncode == 0, r.stderr
    assert (out / "index.html").is_file() and (out / "figures" / "fig6_paired.png").is_file()
    assert "missing: validation stage: no runs recorded" in r.stdout
    assert "missing: spearman" in r.stdout
    r2 = cli("--tables", src, "--out", out, "--n-boot", "300")
    assert "built 0" in r2.stdout


def test_analysis_alone_refuses_a_spec_in_one_line(tmp_path):
    # analysis never imports the engine: a spec's report is the sdo-report command's (sdo.orchestrate.report_cli)
    spec = tmp_path / "study.yaml"
    spec.write_text("study: x\n")
    r = subprocess.run([sys.executable, "-m", "analysis.cli", str(spec)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "sdo.orchestrate.report_cli" in r.stderr
