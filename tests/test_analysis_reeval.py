"""analysis.reeval: repeats of one re-evaluation and contrasts of two stages' (generated files, and the
committed formal files whose summary must rebuild from them)."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from analysis import reeval

ROOT = Path(__file__).resolve().parents[1]
REEVAL = ROOT / "reports" / "formal" / "reeval"


def _file(path: Path, stage: str, returns: dict[tuple[str, int], float], *, envs: int = 512,
          check: bool = True, **over) -> Path:
    runs = []
    for (cond, seed), r in sorted(returns.items()):
        run = {"key": f"{stage}-{cond}-{seed}", "condition": cond, "seed": seed,
               "eval_return": r, "eval_episode_length": r / 2}
        if check:
            run["check_eval_return"] = r + 1.0
            run["check_eval_episode_length"] = r / 2
        runs.append(run)
    doc = {"stage": stage, "code_version": "c0", "envs": envs, "steps": 1000, "seed_offset": 0,
           "device": "gpu:test", "runs": runs, **over}
    path.write_text(json.dumps(doc))
    return path


def _pairs(base: list[float], effect: list[float]) -> dict[tuple[str, int], float]:
    out = {}
    for s, (b, e) in enumerate(zip(base, effect)):
        out[("baseline", s)] = b
        out[("sdo", s)] = b + e
    return out


def test_repeat_identical_and_apart(tmp_path):
    r = _pairs([100, 110, 120, 130], [1, -2, 3, 0])
    a = _file(tmp_path / "a.json", "formal", r)
    same = reeval.summarize(repeat=(str(a), str(_file(tmp_path / "b.json", "formal", r))))
    ep = same["repeat"]["endpoints"]["eval_return"]
    assert ep["n"] == 8 and ep["n_identical"] == 8 and ep["sd"] == 0 and ep["max_abs"] == 0
    assert "check_eval_return" in same["repeat"]["endpoints"]
    moved = dict(r)
    moved[("sdo", 2)] += 4.0
    moved[("baseline", 0)] -= 2.0
    s = reeval.summarize(repeat=(str(a), str(_file(tmp_path / "c.json", "formal", moved))))
    ep = s["repeat"]["endpoints"]["eval_return"]
    assert ep["n_identical"] == 6 and ep["max_abs"] == 4.0
    assert ep["diffs"]["formal-sdo-2"] == 4.0 and ep["diffs"]["formal-baseline-0"] == -2.0
    assert ep["sd"] == pytest.approx(float(__import__("numpy").std([4, -2, 0, 0, 0, 0, 0, 0], ddof=1)))


def test_repeat_without_check_leaves_it_out(tmp_path):
    r = _pairs([100, 110, 120], [1, 2, 3])
    a = _file(tmp_path / "a.json", "formal", r, check=False)
    b = _file(tmp_path / "b.json", "formal", r)
    assert set(reeval.summarize(repeat=(str(a), str(b)))["repeat"]["endpoints"]) == set(reeval.ENDPOINTS)


def test_contrast_of_two_stages(tmp_path):
    a = _file(tmp_path / "a.json", "live", _pairs([100, 110, 120, 130, 140], [-10, -20, 0, -5, -15]))
    c = _file(tmp_path / "c.json", "aa", _pairs([100, 110, 120, 130, 140], [10, 20, 5, 15, 0]))
    s = reeval.summarize(contrast=(str(a), str(c)))["contrast"]["endpoints"]["eval_return"]
    assert s["stage_a"] == "live" and s["stage_b"] == "aa"
    assert s["mean_a"] == pytest.approx(-10.0) and s["mean_b"] == pytest.approx(10.0)
    assert s["mean_diff"] == pytest.approx(20.0)
    assert s["perm_method"] == "exact"
    # every aa effect above every live effect but one tie at 0: the exact test's smallest p is 2/252
    assert 2 / 252 <= s["perm_pvalue"] < 0.05


@pytest.mark.parametrize("mutate, needle", [
    (lambda d: d["runs"][0].pop("seed"), "runs[0]: no 'seed'"),
    (lambda d: d["runs"][1].__setitem__("eval_return", float("nan")), "runs[1].eval_return"),
    (lambda d: d["runs"][1].__setitem__("eval_return", "12"), "runs[1].eval_return"),
    (lambda d: d["runs"].append(dict(d["runs"][0])), "appears twice"),
    (lambda d: d.pop("stage"), "not a re-evaluation file"),
    (lambda d: d.__setitem__("runs", []), "'runs' is empty"),
])
def test_bad_file_is_one_line_exit_2(tmp_path, capsys, mutate, needle):
    p = _file(tmp_path / "a.json", "formal", _pairs([1, 2, 3], [0, 0, 0]))
    d = json.loads(p.read_text())
    mutate(d)
    p.write_text(json.dumps(d))
    ok = _file(tmp_path / "b.json", "formal", _pairs([1, 2, 3], [0, 0, 0]))
    out = tmp_path / "out.json"
    assert reeval.main(["--repeat", str(ok), str(p), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(p) in err and needle in err
    assert not out.exists()


def test_mismatched_files_refused(tmp_path, capsys):
    r = _pairs([1, 2, 3], [0, 1, 2])
    a = _file(tmp_path / "a.json", "formal", r)
    b = _file(tmp_path / "b.json", "formal", r, envs=32)
    assert reeval.main(["--repeat", str(a), str(b)]) == 2
    assert "envs 32 differs" in capsys.readouterr().err
    c = _file(tmp_path / "c.json", "formal", r)
    assert reeval.main(["--contrast", str(a), str(c)]) == 2
    assert "same stage" in capsys.readouterr().err
    (tmp_path / "bad.json").write_text("{")
    assert reeval.main(["--repeat", str(a), str(tmp_path / "bad.json")]) == 2
    assert "not JSON" in capsys.readouterr().err
    assert reeval.main([]) == 2


def test_committed_summary_rebuilds_from_its_files(monkeypatch):
    """reports/formal/reeval/summary_formal_e512.json is what the module makes of the committed files."""
    monkeypatch.chdir(ROOT)  # the summary names its files relative to the repository
    stored = json.loads((REEVAL / "summary_formal_e512.json").read_text())
    rebuilt = reeval.summarize(repeat=tuple(stored["repeat"]["files"]), contrast=tuple(stored["contrast"]["files"]),
                               power=(stored["power"]["file"], stored["power"]["effect_pct"]))
    assert json.loads(json.dumps(rebuilt, sort_keys=True)) == stored
    rep = stored["repeat"]["endpoints"]["eval_return"]
    assert rep["n"] == 10 and rep["n_identical"] < 10  # the Warp GPU does not repeat bit for bit


def test_power_at_a_known_spread(tmp_path):
    """Differences 0, 10, 20, 30, 40 about a baseline mean of 500: sd 15.81; 3 % of 500 is 15."""
    a = _file(tmp_path / "a.json", "aa", _pairs([400, 450, 500, 550, 600], [0, 10, 20, 30, 40]))
    p = reeval.summarize(power=(str(a), 3.0))["power"]
    assert p["mean_baseline"] == pytest.approx(500.0)
    assert p["sd_diff"] == pytest.approx(15.8113883)
    assert p["dz"] == pytest.approx(15 / 15.8113883)
    from analysis.stats import n_required, paired_t_power
    assert p["n_for_80"] == n_required(15 / 15.8113883, power=0.8) and p["n_for_90"] > p["n_for_80"]
    assert p["power_at_n"] == pytest.approx(paired_t_power(15 / 15.8113883, 5))
    assert p["sd_ci_low"] < p["sd_diff"] < p["sd_ci_high"]
    lo_n, hi_n = p["n_for_80_at_sd_ci"]
    assert lo_n <= p["n_for_80"] <= hi_n


@pytest.mark.parametrize("pct, needle", [("0", "positive percentage"), ("-1", "positive percentage"),
                                         ("nan", "positive percentage"), ("x", "not a number")])
def test_power_bad_pct(tmp_path, capsys, pct, needle):
    a = _file(tmp_path / "a.json", "aa", _pairs([1, 2, 3], [0, 1, 3]))
    assert reeval.main(["--power", str(a), pct]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err


def test_power_needs_spread(tmp_path, capsys):
    a = _file(tmp_path / "a.json", "aa", _pairs([1, 2, 3], [2, 2, 2]))
    assert reeval.main(["--power", str(a), "3"]) == 2
    assert "no spread" in capsys.readouterr().err
