"""The dataset figure of the paper: occlusion within a single view, objects per class, object–drone
distances and the proportion of objects within each observation (one UAV image).

Computed from the tables alone. Per-view visibility comes from the ``view_visibility`` field that
``rsdfm simulate`` writes (entry k for camera channel k of :meth:`NuScenesTables.camera_channels`);
datasets without it (Air-Co-Pred) fall back to the annotation's nuScenes visibility level and count an
object as observed by a view when its centre projects into the image.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from rsdfm.data.config import CLASSES, label_of_category
from rsdfm.data.tables import NuScenesTables

if TYPE_CHECKING:
    from matplotlib.figure import Figure

OCCLUSION_BINS = ("0–20%", "20–40%", "40–60%", "60–80%", "80–100%", "100% (hidden)")
DISTANCE_EDGES = np.arange(0, 181, 10.0)
PROPORTION_EDGES = np.linspace(0, 1, 11)
# Fallback visible fraction of a nuScenes visibility token (the middle of its bin).
_TOKEN_FRACTION = {"1": 0.2, "2": 0.5, "3": 0.7, "4": 0.9}


def dataset_statistics(root: Path | str, version: str | None = None) -> dict[str, Any]:
    """Numbers behind the four charts (JSON-serialisable)."""
    tables = NuScenesTables(root, version)
    views_of_sample = {
        s["token"]: list(tables.camera_views(s["token"]).values()) for s in tables.tables["sample"]
    }
    channels = tables.camera_channels()
    # view_visibility[k] belongs to camera channel k, whichever views a sample actually has.
    camera_index = {channel: k for k, channel in enumerate(channels)}

    occlusion = np.zeros(len(OCCLUSION_BINS), np.int64)
    per_class_annotations = dict.fromkeys(CLASSES, 0)
    per_class_instances: dict[str, set[str]] = {c: set() for c in CLASSES}
    distances: list[float] = []
    seen_by = np.zeros(len(channels) + 1, np.int64)
    # Per (sample, channel): objects it sees; per sample: objects any view sees.
    seen_in_view: dict[tuple[str, str], int] = {}
    seen_in_sample: dict[str, int] = {}
    for row in tables.tables["sample_annotation"]:
        instance = tables.get("instance", row["instance_token"])
        label = label_of_category(tables.get("category", instance["category_token"])["name"])
        if label is None:
            continue
        name = CLASSES[label]
        per_class_annotations[name] += 1
        per_class_instances[name].add(row["instance_token"])
        views = views_of_sample.get(row["sample_token"], [])
        centre = np.asarray(row["translation"], dtype=np.float64)
        fractions = row.get("view_visibility")
        n_seeing = 0
        for view in views:
            if fractions is not None:
                k = camera_index[view.channel]
                fraction = fractions[k] if k < len(fractions) else None
            else:  # no per-view visibility: the annotation's level where the centre is in the image
                inside = NuScenesTables.centre_in_image(
                    centre[None], view.cam_to_world, view.intrinsics, view.size
                )
                fraction = _TOKEN_FRACTION.get(row.get("visibility_token", "4"), 0.9) if inside[0] else None
            if fraction is None:
                continue
            hidden = fraction <= 0.0
            occlusion[len(OCCLUSION_BINS) - 1 if hidden else min(int((1.0 - fraction) * 5), 4)] += 1
            if fraction >= 0.1:
                n_seeing += 1
                distances.append(float(np.linalg.norm(view.cam_to_world[:3, 3] - centre)))
                key = (row["sample_token"], view.channel)
                seen_in_view[key] = seen_in_view.get(key, 0) + 1
        n_seeing = int(row.get("num_views_visible", n_seeing))
        seen_by[min(n_seeing, len(channels))] += 1
        if n_seeing:
            seen_in_sample[row["sample_token"]] = seen_in_sample.get(row["sample_token"], 0) + 1

    proportions: dict[str, list[float]] = {c: [] for c in channels}
    for sample_token, views in views_of_sample.items():
        total = seen_in_sample.get(sample_token, 0)
        if total == 0:
            continue
        for view in views:
            proportions[view.channel].append(seen_in_view.get((sample_token, view.channel), 0) / total)
    distance_hist, _ = np.histogram(distances, bins=DISTANCE_EDGES)
    return {
        "root": str(root),
        "tables": str(tables.table_dir),
        "scenes": len(tables.tables["scene"]),
        "samples": len(tables.tables["sample"]),
        "images": sum(len(v) for v in views_of_sample.values()),
        "occlusion_within_single_view": {"bins": list(OCCLUSION_BINS), "counts": occlusion.tolist()},
        "objects_per_class": {
            "annotations": per_class_annotations,
            "instances": {c: len(s) for c, s in per_class_instances.items()},
        },
        "object_drone_distance_m": {
            "edges": DISTANCE_EDGES.tolist(),
            "counts": distance_hist.tolist(),
            "mean": float(np.mean(distances)) if distances else None,
            "median": float(np.median(distances)) if distances else None,
        },
        "objects_seen_by_n_uavs": {"n": list(range(len(channels) + 1)), "counts": seen_by.tolist()},
        "proportion_of_objects_per_observation": {
            c: {
                "mean": float(np.mean(p)) if p else None,
                "histogram": np.histogram(p, bins=PROPORTION_EDGES)[0].tolist(),
            }
            for c, p in proportions.items()
        },
        "proportion_edges": PROPORTION_EDGES.tolist(),
    }


def plot_statistics(stats: dict[str, Any], out_dir: Path) -> list[Path]:
    """Write the four charts as PNGs; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []

    def save(fig: Figure, name: str) -> None:
        path = out_dir / name
        fig.tight_layout()
        fig.savefig(path, dpi=120)
        plt.close(fig)
        paths.append(path)

    occ = stats["occlusion_within_single_view"]
    fig, ax = plt.subplots(figsize=(6, 4))
    total = max(sum(occ["counts"]), 1)
    ax.bar(occ["bins"], [100 * c / total for c in occ["counts"]], color="#4c72b0")
    ax.set_xlabel("occluded part of the object in a view")
    ax.set_ylabel("% of object views")
    ax.set_title("Occlusion within a single view")
    ax.tick_params(axis="x", rotation=20)
    save(fig, "occlusion_single_view.png")

    per_class = stats["objects_per_class"]
    fig, ax = plt.subplots(figsize=(6, 4))
    x = np.arange(len(CLASSES))
    ax.bar(x - 0.2, [per_class["annotations"][c] for c in CLASSES], 0.4, label="annotations (boxes)")
    ax.bar(x + 0.2, [per_class["instances"][c] for c in CLASSES], 0.4, label="instances (tracks)")
    ax.set_xticks(x, CLASSES)
    ax.set_yscale("log")
    ax.set_ylabel("count")
    ax.set_title("Number of objects per class")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=2, frameon=False)
    save(fig, "objects_per_class.png")

    dist = stats["object_drone_distance_m"]
    fig, ax = plt.subplots(figsize=(6, 4))
    edges = np.array(dist["edges"])
    ax.bar(edges[:-1], dist["counts"], width=np.diff(edges), align="edge", color="#55a868", edgecolor="white")
    ax.set_xlabel("distance between object and drone camera (m)")
    ax.set_ylabel("object views")
    ax.set_title("Distance between objects and drones")
    save(fig, "object_drone_distance.png")

    prop = stats["proportion_of_objects_per_observation"]
    seen = stats["objects_seen_by_n_uavs"]
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(10, 4))
    names = list(prop)
    ax0.bar(names, [100 * (prop[c]["mean"] or 0) for c in names], color="#c44e52")
    ax0.set_ylabel("% of the sample's observed objects")
    ax0.set_title("Objects within each observation (mean)")
    ax1.bar([str(n) for n in seen["n"]], seen["counts"], color="#8172b2")
    ax1.set_xlabel("number of UAVs that see the object")
    ax1.set_ylabel("annotations")
    ax1.set_title("Objects seen by n UAVs")
    save(fig, "objects_per_observation.png")
    return paths


def write_statistics(root: Path | str, out_dir: Path, version: str | None = None) -> dict[str, Any]:
    """Compute the statistics, write ``dataset_stats.json`` and the four PNGs under ``out_dir``."""
    stats = dataset_statistics(root, version)
    figures = plot_statistics(stats, out_dir)
    stats["figures"] = [str(p) for p in figures]
    with open(out_dir / "dataset_stats.json", "w") as f:
        json.dump(stats, f, indent=1)
    return stats
