"""``benchmark.md`` (the paper's Tables I–VI from ``benchmark.json``) and ``bandwidth.png``."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

# The long-range score of each task in the bandwidth figure and the ablation tables.
SCORES = (("det", "mAP"), ("seg", "PQ"), ("pred", "VPQ"))


def score(scope: dict[str, Any], task: str, name: str) -> float | None:
    """One figure of a ``long``/``short`` object (None where the task was not evaluated)."""
    values = scope if task == "det" else scope.get(task)
    return None if values is None else values.get(name)


def all_results(document: dict[str, Any]) -> list[dict[str, Any]]:
    """Every RESULT of a ``benchmark.json`` document: methods, ablation, windows, wire and sweeps."""
    sweeps = [result for sweep in document.get("sweep", {}).values() for result in sweep["values"].values()]
    parts = ("methods", "ablation", "window", "wire")
    return [result for part in parts for result in document.get(part, {}).values()] + sweeps


def evaluated_scores(results: list[dict[str, Any]]) -> list[tuple[str, str]]:
    """The ``(task, score)`` of :data:`SCORES` that some result has."""
    return [
        (task, key) for task, key in SCORES if any(score(r["long"], task, key) is not None for r in results)
    ]


def _cell(value: float | None, digits: int = 4) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    lines = [
        "| " + " | ".join(header) + " |",
        "|" + "|".join("---:" if i else "---" for i in range(len(header))) + "|",
    ]
    return lines + ["| " + " | ".join(row) + " |" for row in rows]


def _traffic(result: dict[str, Any]) -> list[str]:
    """A row's seeds and traffic columns."""
    return [
        ", ".join(map(str, result["seeds"])),
        f"{result['bytes_per_message']:,.0f}",
        f"{result['transmission_ratio']:.4f}",
    ]


def _rows(
    results: dict[str, dict[str, Any]], columns: list[tuple[str, str, str]], label: Callable[[str], str] = str
) -> list[list[str]]:
    """One row per result: its label, traffic and each ``(scope, task, name)`` column."""
    return [
        [
            label(name),
            *_traffic(result),
            *(_cell(score(result[scope], task, key)) for scope, task, key in columns),
        ]
        for name, result in results.items()
    ]


def markdown(document: dict[str, Any]) -> str:
    """Tables I–VI of a ``benchmark.json`` document."""
    methods = document["methods"]
    has = {task for task, _ in evaluated_scores(list(methods.values()))}
    # The thread count decides a cell's speed, not its result (`cells.decisive`): a run sets it.
    decisive_settings = {key: value for key, value in document["set"].items() if key != "train.num_threads"}
    lines = [
        f"# Benchmark `{document['suite']}`",
        "",
        f"Run config `{document['config']}` with {decisive_settings}, data `{document['data']}` (val split"
        + (f", first {document['eval_max_batches']} samples" if document["eval_max_batches"] else "")
        + f"), suite seeds {document['seeds']} (a row's own in its column). Bytes: mean encoded bytes one "
        "sender puts on one link per frame "
        "(every round and handshake); ratio: over the fp32 full BEV. Scores are the mean over a row's seeds.",
    ]
    traffic = ["seeds", "bytes/msg", "ratio"]
    tables = [
        (
            "I. 3D detection",
            ("det", "mAP"),
            [("long", "det", k) for k in ("mAP", "mATE", "mASE", "mAOE")] + [("short", "det", "mAP")],
        ),
        (
            "II. BEV instance segmentation",
            ("seg", "PQ"),
            [("long", "seg", k) for k in ("IoU", "PQ", "SQ", "RQ")]
            + [("short", "seg", "IoU"), ("short", "seg", "PQ")],
        ),
        (
            "III. Trajectory prediction",
            ("pred", "VPQ"),
            [
                ("long", "pred", "IoU"),
                ("long", "pred", "VPQ"),
                ("short", "pred", "IoU"),
                ("short", "pred", "VPQ"),
            ],
        ),
    ]
    for title, (task, _), columns in tables:
        if task not in has:
            continue
        header = ["method", *traffic, *(f"{key} {scope}" for scope, _, key in columns)]
        lines += ["", f"## {title}", "", *_table(header, _rows(methods, columns))]
    # The sections' columns: every task some result has (a part run may hold no method yet).
    summary = [("long", task, key) for task, key in evaluated_scores(all_results(document))]
    summary_header = [f"{key} long" for _, _, key in summary]
    sections: list[tuple[str, str, str, Callable[[str], str]]] = [
        ("ablation", "IV. Module ablation (GBG × HLFDC)", "cell", str),
        (
            "window",
            "V. HLFDC window M (ratio of floats 0.5 + 0.5/M²)",
            "M",
            lambda m: f"{m} ({0.5 + 0.5 / int(m) ** 2:.4f})",
        ),
        ("wire", "VI. Wire choices of the RS-DFM model at evaluation", "wire", str),
    ]
    for part, title, first, label in sections:
        if document.get(part):
            header = [first, *traffic, *summary_header]
            lines += ["", f"## {title}", "", *_table(header, _rows(document[part], summary, label))]
    for method, sweep in document.get("sweep", {}).items():
        header = [sweep["key"], *traffic, *summary_header]
        title = f"VII. {method} over `{sweep['key']}` at evaluation"
        lines += ["", f"## {title}", "", *_table(header, _rows(sweep["values"], summary))]
    return "\n".join(lines) + "\n"


def bandwidth_figure(document: dict[str, Any], path: Path) -> None:
    """Long-range mAP (and PQ, VPQ where evaluated) against bytes per message on a log axis: a point per
    method, RS-DFM's curves over the window M and the wire choices, a curve per sweep (Where2comm over
    its threshold); methods that send nothing are horizontal lines. Writes nothing while the document
    has no result."""
    panels = evaluated_scores(all_results(document))
    if not panels:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = document["methods"]
    figure, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 4.2), squeeze=False)
    for ax, (task, key) in zip(axes[0], panels, strict=True):
        for name, result in methods.items():
            value = score(result["long"], task, key)
            if value is None:
                continue
            if result["bytes_per_message"] > 0:
                ax.scatter(result["bytes_per_message"], value, zorder=3)
                ax.annotate(
                    name,
                    (result["bytes_per_message"], value),
                    textcoords="offset points",
                    xytext=(4, 4),
                    fontsize=8,
                )
            else:
                ax.axhline(value, linestyle="--", linewidth=1, color="grey")
                ax.annotate(name, (0.01, value), xycoords=("axes fraction", "data"), fontsize=8, color="grey")
        curves = [
            ("RS-DFM over M", document.get("window", {}), "o-", "M={}"),
            ("RS-DFM over wire", document.get("wire", {}), "s:", "{}"),
            *(
                (f"{method} over {sweep['key'].rsplit('.', 1)[-1]}", sweep["values"], "^--", "{}")
                for method, sweep in document.get("sweep", {}).items()
            ),
        ]
        for label, results, style, point_label in curves:
            curve = sorted(
                (r["bytes_per_message"], score(r["long"], task, key), point_label.format(name))
                for name, r in results.items()
                if r["bytes_per_message"] > 0 and score(r["long"], task, key) is not None
            )
            if curve:
                xs, ys, _ = zip(*curve, strict=True)
                (line,) = ax.plot(xs, ys, style, linewidth=1, markersize=4, label=label)
                for x, y, name in curve:  # each point's setting, small, in its curve's colour
                    ax.annotate(
                        name,
                        (x, y),
                        textcoords="offset points",
                        xytext=(3, -8),
                        fontsize=6,
                        color=line.get_color(),
                    )
        ax.set_xscale("log")
        ax.set_xlabel("bytes per message (one sender, one link, one frame)")
        ax.set_ylabel(f"long-range {key}")
        ax.grid(True, which="both", linewidth=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8, loc="lower right")
    figure.suptitle(f"Bandwidth and accuracy, suite {document['suite']}")
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=120)
    plt.close(figure)
