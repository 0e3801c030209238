"""Method comparison (paper §5.1, docs/method.md §8): every method on one preset over several seeds.

    rivc compare --preset cartpole-quick --seeds 0 1 2 --out runs/compare

Each (method, seed) is an ordinary run directory under ``--out``; existing complete runs are
reused, unfinished ones resumed, so an interrupted comparison continues where it stopped. The
result is ``summary.json``, ``summary.md`` (final SNN reward mean ± std over seeds, its ratio
to RIVC next to the paper's, mean agreement) and ``comparison.png`` (learning curves).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rivc.io import atomic_write_json, atomic_write_text
from rivc.learn.config import preset
from rivc.learn.methods import METHODS
from rivc.learn.run import CONFIG, read_metrics, resume, train

PAPER_RATIO_CARTPOLE = {"rivc": 1.0, "rivc-no-gio": 0.75, "rivc-no-quant": 0.75,
                        "r-stdp": 0.14, "fpnn-cvi": 1.0, "drl2snn": None}
"""Total reward relative to RIVC on CartPole as the paper reports it (docs/method.md §8; the paper
gives no number for DRL2SNN on CartPole beyond its low agreement rate)."""

PAPER_RATIO_VISUAL_SERVO = {"rivc": 1.0, "rivc-no-gio": 0.83, "r-stdp": 0.0}
"""Visual servo (docs/method.md §8): only RIVC learns, RIVC w/o GIO ≈ 83% of RIVC, R-STDP does not
progress (0). The paper does not say how it forms a ratio of negative rewards."""

PAPER_RATIOS = {"CartPole-v1": PAPER_RATIO_CARTPOLE, "VisualServo-v0": PAPER_RATIO_VISUAL_SERVO}


def ratio_baseline(env_id: str, horizon: int) -> float:
    """What a ratio to RIVC is measured from: 0 for CartPole (rewards are positive), the
    random policy's mean return for the image tasks, whose rewards are negative — their ratio
    is ``(R − R_random) / (R_rivc − R_random)``, the share of RIVC's gain over random."""
    from rivc.envs.baselines import STILL_ACTION, reference_returns

    if env_id not in STILL_ACTION:
        return 0.0
    return reference_returns(env_id, horizon=horizon, episodes=20)["random"]["mean"]


def run_all(*, preset_name: str, methods: list[str], seeds: list[int], out: Path,
            overrides: dict | None = None, progress=print) -> dict:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results: dict[str, list[dict]] = {}
    for method in methods:
        for seed in seeds:
            cfg = preset(preset_name, method=method, seed=seed, **(overrides or {}))
            run_dir = out / f"{method}__{seed}"
            done = len(read_metrics(run_dir)) if (run_dir / CONFIG).exists() else 0
            if done >= cfg.iterations:
                progress(f"{method} seed {seed}: done already")
            elif (run_dir / CONFIG).exists():
                resume(run_dir, progress=lambda s: None)
            else:
                progress(f"{method} seed {seed}: training ...")
                train(cfg, run_dir, progress=lambda s: None)
            rows = read_metrics(run_dir)
            results.setdefault(method, []).append(
                {"seed": seed, "rows": rows, "final": rows[-1]["reward_mean"]})
            progress(f"{method} seed {seed}: final SNN reward {rows[-1]['reward_mean']:.1f}")
    base_cfg = preset(preset_name, **(overrides or {}))
    zero = ratio_baseline(base_cfg.env, base_cfg.horizon)
    summary = summarize(results, paper=PAPER_RATIOS.get(base_cfg.env, {}), zero=zero)
    atomic_write_json(out / "summary.json", summary)
    atomic_write_text(out / "summary.md", table(summary, preset_name, seeds, zero=zero))
    plot(results, out / "comparison.png", title=f"{preset_name}, seeds {seeds}")
    return summary


def summarize(results: dict[str, list[dict]], *, paper: dict | None = None,
              zero: float = 0.0) -> dict:
    """Per method: final reward mean/std, ratio to RIVC measured from ``zero``
    (:func:`ratio_baseline`), the paper's ratio, agreement and seconds per run."""
    paper = PAPER_RATIO_CARTPOLE if paper is None else paper
    summary = {}
    base = np.mean([r["final"] for r in results["rivc"]]) - zero if "rivc" in results else None
    for method, runs in results.items():
        finals = np.asarray([r["final"] for r in runs])
        agree = [r["rows"][-1]["agreement"] for r in runs if r["rows"][-1]["agreement"] is not None]
        summary[method] = {
            "final_mean": float(finals.mean()), "final_std": float(finals.std()),
            "finals": finals.tolist(),
            "ratio_to_rivc": None if not base else float((finals.mean() - zero) / base),
            "paper_ratio": paper.get(method),
            "agreement_mean": float(np.mean(agree)) if agree else None,
            "seconds": float(np.mean([sum(x["collect_s"] + x["update_s"] + x["convert_s"]
                                          for x in r["rows"]) for r in runs])),
        }
    return summary


def table(summary: dict, preset_name: str, seeds: list[int], *, zero: float = 0.0) -> str:
    lines = [f"Final SNN reward (last iteration, mean ± std over seeds {seeds}), {preset_name}"]
    if zero:
        lines.append(f"Ratios to RIVC are of the gain over a random policy ({zero:.1f}).")
    lines += ["", "| method | final reward | ratio to RIVC | paper's ratio | agreement | s/run |",
              "|---|---|---|---|---|---|"]
    for m, s in summary.items():
        ratio = "—" if s["ratio_to_rivc"] is None else f"{s['ratio_to_rivc']:.2f}"
        paper = "—" if s["paper_ratio"] is None else f"{s['paper_ratio']:.2f}"
        agree = "n/a" if s["agreement_mean"] is None else f"{s['agreement_mean']:.2f}"
        lines.append(f"| {m} | {s['final_mean']:.1f} ± {s['final_std']:.1f} | {ratio} | "
                     f"{paper} | {agree} | {s['seconds']:.0f} |")
    return "\n".join(lines) + "\n"


def plot(results: dict[str, list[dict]], path: Path, title: str = "") -> None:
    """Mean SNN reward per iteration over seeds (band: ± std), one line per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for method, runs in results.items():
        n = min(len(r["rows"]) for r in runs)
        curves = np.asarray([[row["reward_mean"] for row in r["rows"][:n]] for r in runs])
        it = np.arange(1, n + 1)
        ax.plot(it, curves.mean(0), label=method)
        ax.fill_between(it, curves.mean(0) - curves.std(0), curves.mean(0) + curves.std(0),
                        alpha=0.15)
    ax.set_xlabel("iteration")
    ax.set_ylabel("SNN total reward per episode")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def default_methods() -> list[str]:
    return list(METHODS)
