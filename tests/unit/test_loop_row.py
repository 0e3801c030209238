"""The progress line of an iteration (rivc.learn.loop.format_row): what it says, from the row."""

from rivc.learn.loop import format_row

ROW = {"iteration": 6, "reward_mean": 17.5, "reward_std": 13.1, "agreement": 0.989,
       "loss": 0.9506, "collect_s": 0.09, "convert_s": 0.007, "update_s": 1.27,
       "grad_steps_per_s": 584.2, "compiling": False}


def test_a_plain_iteration():
    line = format_row(ROW, 25)
    assert line == ("iter   7/25  reward   17.5 ±  13.1  agree 0.989  loss   0.9506  collect  "
                    "0.09s  convert 0.007s  update  1.27s (584 steps/s)")


def test_an_iteration_beside_the_compile_says_so():
    line = format_row(ROW | {"compiling": True, "grad_steps_per_s": 12.0}, 25)
    assert line.endswith("update  1.27s (12 steps/s, while the update step compiled)")


def test_an_iteration_with_neurobench_metrics_shows_them():
    row = ROW | {"nb_activation_sparsity": 0.8595, "nb_effective_acs": 90217.4,
                 "nb_effective_macs": 12621.0}
    assert format_row(row, 25).endswith(
        "(584 steps/s)  neurobench: sparsity 0.860, 90217 ACs, 12621 MACs")


def test_rows_of_older_runs_without_the_new_keys_still_print():
    old = {k: v for k, v in ROW.items() if k != "compiling"}
    assert format_row(old, 25).endswith("(584 steps/s)")
