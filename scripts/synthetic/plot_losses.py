"""Loss curves of training runs: for each run folder under RUNS (a metrics.parquet), the
weighted terms (`loss_<term>_weighted`) and the validation loss against step, on a log
scale, as OUT/<run>.png.

    python scripts/synthetic/plot_losses.py RUNS OUT
"""
import os
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402


def plot(run, name, out):
    table = pq.read_table(os.path.join(run, "metrics.parquet")).to_pydict()
    steps = table["step"]
    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    for column in sorted(c for c in table if c.endswith("_weighted")):
        values = table[column]
        if max(values) <= 0:
            continue  # a term switched off (λ = 0) or not counting yet
        label = column[len("loss_"):-len("_weighted")]
        ax.plot(steps, [v if v > 0 else float("nan") for v in values], lw=0.8, label=f"λ·{label}")
    ax.plot(steps, table["loss"], lw=1.2, color="black", label="total")
    val = [(s, v) for s, v in zip(steps, table["validation_loss"]) if v is not None]
    if val:
        ax.plot([s for s, _ in val], [v for _, v in val], "o-", color="crimson", ms=4, label="validation")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss (natural units, weighted)")
    ax.set_title(f"{name}: training terms and validation loss")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(os.path.join(out, f"{name}.png"))
    plt.close(fig)


def main():
    runs, out = sys.argv[1], sys.argv[2]
    os.makedirs(out, exist_ok=True)
    for name in sorted(os.listdir(runs)):
        if os.path.isfile(os.path.join(runs, name, "metrics.parquet")):
            plot(os.path.join(runs, name), name, out)
            print(f"{out}/{name}.png")


if __name__ == "__main__":
    main()
