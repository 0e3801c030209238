import json

from rivc.learn.run import read_metrics


def test_compare_runs_every_method_through_the_same_loop(rivc, tmp_path):
    out = tmp_path / "cmp"
    methods = ["rivc", "rivc-no-gio", "rivc-no-quant", "drl2snn", "fpnn-cvi", "r-stdp"]
    proc = rivc("compare", "--preset", "tiny", "--methods", *methods, "--seeds", "0",
                "--out", out)
    assert "| method | final reward" in proc.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) == set(methods)
    assert (out / "comparison.png").read_bytes()[:4] == b"\x89PNG"
    # every method logs the same metrics per iteration
    keys = [set(read_metrics(out / f"{m}__0")[-1]) for m in methods]
    assert all(k == keys[0] for k in keys)
    assert summary["r-stdp"]["agreement_mean"] is None
    assert 0 <= summary["drl2snn"]["agreement_mean"] <= 1
    # a second call reuses the finished runs
    again = rivc("compare", "--preset", "tiny", "--methods", "rivc", "--seeds", "0",
                 "--out", out)
    assert "done already" in again.stdout


def test_train_each_method_from_the_cli(rivc, tmp_path):
    for method in ("drl2snn", "r-stdp"):
        out = tmp_path / method
        rivc("train", "--preset", "tiny", "--method", method, "--out", out, "--quiet")
        assert json.loads((out / "config.json").read_text())["method"] == method
        res = json.loads(rivc("eval", out, "--episodes", "2", "--json").stdout)
        assert len(res["snn"]["returns"]) == 2
        assert ("qnn" in res) == (method != "r-stdp")
    proc = rivc("train", "--preset", "tiny", "--method", "ppo", check=False)
    assert proc.returncode != 0 and "method must be one of" in proc.stderr
