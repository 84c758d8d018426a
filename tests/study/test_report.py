"""study.report: the Fig. 4-style success-against-scale table and plot from result files."""

from __future__ import annotations


def test_report_plots_success_against_scale_when_a_data_type_has_several_sizes(tmp_path):
    """Two sizes of one data type: the report adds the Fig. 4-style table and plot (result files written with
    evals.results, the format the evaluations write)."""
    from evals.results import make_record, write_result
    from study.cells import build_graph
    from study.config import load_study
    from study.report import make_report

    file = tmp_path / "scale.toml"
    file.write_text('name = "scale"\n[[data]]\nname = "inet-100"\nrecipe = "sample-inet"\nsize = 100\n'
                    '[[data]]\nname = "inet-200"\nrecipe = "sample-inet"\nsize = 200\n'
                    '[[method]]\nname = "slotmim"\npreset = "cpu-smoke"\n')
    out = tmp_path / "out"
    values = {("inet-100", 0): [20.0, 40.0], ("inet-100", 1): [30.0, 50.0], ("inet-200", 0): [60.0, 80.0]}
    for (data, seed), (a, b) in values.items():
        enc = f"slotmim:{out}/runs/{data}/slotmim/s{seed}/teacher.safetensors"
        records = [make_record("manipulation", enc, "success_rate", v, method="slotmim", pretrain_dataset=data,
                               task=task, seed=0, suite="metaworld", success_rule="hu")
                   for task, v in (("hammer-v3", a), ("door-open-v3", b))]
        write_result(out / "results" / "manipulation" / f"{data}-s{seed}.json", "manipulation", records)
        write_result(out / "results" / "objectness" / f"{data}-s{seed}.json", "objectness",
                     [make_record("objectness", enc, "jaccard_void_bug", 40.0 + seed, method="slotmim",
                                  pretrain_dataset=data, task="voc2012-val", seed=seed)])
    summary = make_report(out, build_graph(load_study(str(file)), out))
    assert summary["scaling"].is_file()
    table = (out / "report" / "success_vs_scale.md").read_text()
    # inet-100: two pre-training seeds with task means 30 and 40 -> 35 +- 7.1; inet-200: one seed, 70
    assert "| slotmim | Object | 100 | 35.0 | 7.1 | 2 |" in table
    assert "| slotmim | Object | 200 | 70.0 | 0.0 | 1 |" in table
    assert "Success vs. pre-training set size" in (out / "report" / "report.md").read_text()
