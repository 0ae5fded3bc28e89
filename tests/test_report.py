"""``bidex report``: docs/results.md and the README's headline figures are views of
results/*.json, and the committed ones are current (after changing a results file, run
``bidex report`` and commit docs/results.md and README.md with it)."""

import json
import re

from bidex.cli import main
from bidex.paths import ROOT
from bidex.report import (
    HEADLINE_END,
    HEADLINE_START,
    REPORT_PATH,
    build_report,
    headline_lines,
    load_results,
    with_headline,
)


def _committed():
    return load_results(ROOT / "results", tracked_only=True)


def test_the_committed_page_is_what_bidex_report_makes():
    assert REPORT_PATH.read_text() == build_report(_committed()), (
        "docs/results.md is stale: run `bidex report` and commit it")


def test_the_readme_headline_figures_are_what_bidex_report_makes():
    readme = (ROOT / "README.md").read_text()
    assert HEADLINE_START in readme and HEADLINE_END in readme
    assert with_headline(readme, _committed()) == readme, (
        "README.md's headline figures are stale: run `bidex report` and commit README.md")


def test_every_committed_result_records_its_command_and_commit():
    for stem, data in _committed().items():
        block = data.get("provenance")
        assert block, f"results/{stem}.json has no provenance"
        assert re.fullmatch(r"[0-9a-f]{40}", block["commit"] or ""), stem
        assert set(block) >= {"command", "dirty", "checkpoints", "data_manifest_sha256",
                              "protocol_version"}, stem  # fmt: skip
        for path in block["checkpoints"]:  # never a scratch path outside the checkout
            assert not path.startswith(("out/", "/")), (stem, path)


def test_every_plot_the_page_links_exists():
    links = re.findall(r"!\[[^]]*\]\(\.\./([^)]+)\)", REPORT_PATH.read_text())
    assert links, "the page links no plot"
    for link in links:
        assert (ROOT / link).is_file(), link


def _agg(n_success: int, n: int) -> dict:
    return {"n_success": n_success, "n": n, "success_rate": n_success / n, "diversity_m": 0.3}


def _write_results(folder):
    rows = [{"method": m, "steps": s, "paper": None,
             "groups": {"seen": _agg(1, 10), "unseen": _agg(u, 10), "lamp": None,
                        "basket": None}}
            for m, s, u in (("bimangrasp", 1000, 2), ("bimangrasp", 10000, 5),
                            ("ours", 1000, 7))]  # fmt: skip
    files = {
        "table1": {"command": "bidex eval table1", "candidates_per_object": 10, "rows": rows,
                   "skipped": {}},
        "sim_trials": {"command": "bidex trials", "rows": [
            {"method": "ours", "trials": 9, "successes": 4}]},
        "odd_one": {"command": "bidex something", "value": 3},
        "bench_predict": {"command": "bidex bench predict", "points": 8192, "median_ms": 12.5,
                          "min_ms": 11.0, "threads": 2, "trained_weights": True,
                          "machine": {"cpu_count": 2, "load_avg_1m_before": 0.5,
                                      "load_avg_1m_after": 1.5}, "wall_s": 3.0},
    }
    folder.mkdir(parents=True, exist_ok=True)
    for stem, data in files.items():
        (folder / f"{stem}.json").write_text(json.dumps(data))


def test_the_page_and_headlines_follow_the_results(tmp_path):
    results = tmp_path / "results"
    _write_results(results)
    loaded = load_results(results)
    lines = headline_lines(loaded)
    assert lines == [
        "- **Table I**, validated grasps on 1 unseen object: ours 70.0 % (7/10) at 1K steps; "
        "BimanGrasp 20.0 % (2/10) at 1K, 50.0 % (5/10) at 10K.",
        "- **Simulated trials** (perception to lift, in process): ours 4/9.",
    ]
    page = build_report(loaded)
    assert "| ours | 1000 | 10.0 % (1/10) | 70.0 % (7/10) | — |" in page
    assert "## odd_one" in page and "`bidex something`" in page  # an unknown file: listed
    assert "Provenance: none recorded." in page
    assert "median 12.5 ms, fastest 11.0 ms" in page and "load average 0.5 before" in page

    table1 = json.loads((results / "table1.json").read_text())
    table1["rows"][2]["groups"]["unseen"] = _agg(8, 10)
    (results / "table1.json").write_text(json.dumps(table1))
    assert "80.0 % (8/10)" in build_report(load_results(results))
    # a figure whose inputs changed since it was measured says so beside its provenance
    table1["provenance"] = {"commit": "0" * 40, "stale": "measured on earlier parts."}
    (results / "table1.json").write_text(json.dumps(table1))
    assert "commit 000000000000;" in build_report(load_results(results))
    assert "**Stale:** measured on earlier parts." in build_report(load_results(results))


def test_bidex_report_writes_checks_and_updates_a_headline_block(tmp_path, monkeypatch):
    import bidex.report as report

    results, page = tmp_path / "results", tmp_path / "docs" / "results.md"
    _write_results(results)
    readme = tmp_path / "README.md"
    readme.write_text(f"# X\n\n{HEADLINE_START}\nold figures\n{HEADLINE_END}\n\nrest\n")
    monkeypatch.setattr(report, "README_PATH", readme)
    args = ["report", "--results", str(results), "--out", str(page)]
    assert main([*args, "--check"]) == 1  # nothing written yet
    assert main(args) == 0
    assert page.read_text() == build_report(load_results(results))
    text = readme.read_text()
    assert "old figures" not in text and "ours 70.0 % (7/10)" in text and text.endswith("rest\n")
    assert main([*args, "--check"]) == 0
    page.write_text(page.read_text() + "a hand edit\n")
    assert main([*args, "--check"]) == 1


def test_another_object_sets_results_get_their_own_sections(tmp_path):
    results = tmp_path / "results"
    _write_results(results)
    rows = [{"method": "ours", "steps": 1000, "paper": None,
             "groups": {"seen": None, "unseen": _agg(3, 10), "toy": _agg(1, 4)}}] + [
        {"method": "bimangrasp", "steps": s, "paper": None,
         "groups": {"seen": None, "unseen": _agg(k, 10), "toy": _agg(0, 4)}}
        for s, k in ((1000, 1), (10000, 4))]  # fmt: skip
    (results / "real").mkdir()
    categories = [{"category": "toy", "split": "novel", "n_objects": 1,
                   "methods": {"ours@1000": _agg(1, 4)}, "ours_failures": {"slip": 3}}]
    (results / "real" / "table1.json").write_text(json.dumps(
        {"command": "bidex eval table1 --set real", "candidates_per_object": 2, "rows": rows,
         "categories": categories}))
    (results / "real" / "eval_records.json").write_text(json.dumps({"records": [{}, {}]}))
    loaded = load_results(results)
    assert {"real/table1", "real/eval_records", "table1"} <= set(loaded)
    page = build_report(loaded)
    assert "## Real objects: Table I on real household meshes" in page
    assert "`results/real/table1.json`: `bidex eval table1 --set real`" in page
    assert "| method | steps | seen | unseen | toy | paper (s/u/l/b) |" in page
    assert "| ours | 1000 | — | 30.0 % (3/10) | 25.0 % (1/4) | — |" in page
    assert "| toy | novel | 1 | 25.0 % (1/4) | — | — | slip 3 |" in page
    assert "`results/real/eval_records.json` holds 2 records" in page
    assert "## real/eval_records" not in page
    assert ("- **Real meshes**, 5 unseen household objects: ours 30.0 % (3/10) at 1K steps; "
            "BimanGrasp 10.0 % (1/10) at 1K, 40.0 % (4/10) at 10K.") in headline_lines(loaded)
