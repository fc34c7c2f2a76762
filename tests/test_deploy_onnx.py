"""`rsdfm export --onnx`: the two graphs and their model.json, and onnxruntime against torch on the demo
scene (BEV maps within 1e-4 relative, detections, instances and their future alike).

The fast checks export a randomly initialised tiny model with every task (one export per module, about a
minute) and compare every map; the slow one exports the shipped checkpoint and compares what is decoded
from the maps too (an untrained model's heat and centerness maps are flat: which of two cells equal to
1e-6 is a peak is a coin toss there, not a property of the export).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch

import rsdfm
from rsdfm import codec
from rsdfm.cli import main
from rsdfm.config import RunConfig, load_config
from rsdfm.data import Sample, make_dataset
from rsdfm.geometry import box_corners_xy
from rsdfm.models import RSDFM, build_model, exchange
from rsdfm.models.checkpoint import model_from_checkpoint, save_checkpoint
from rsdfm.models.heads.prediction import temporal_input
from rsdfm.session.config import load_session_config, resolve_path
from rsdfm.session.demo import scene_indices

onnx = pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

from rsdfm.deploy.export import NAME_SCOPES  # noqa: E402 (after the extra is known to be there)
from rsdfm.deploy.manifest import read_manifest  # noqa: E402
from rsdfm.deploy.onnx_model import OnnxModel  # noqa: E402

UAVS = 5
KEYFRAMES = 3
# Relative difference allowed between onnxruntime and torch: of a map, max |onnx − torch| / max |torch|.
MAP_TOLERANCE = 1e-4
SCORE_TOLERANCE = 1e-4


@dataclass(frozen=True)
class Exported:
    checkpoint: Path
    directory: Path
    model: RSDFM
    config: RunConfig
    onnx: OnnxModel


def _export(checkpoint: Path, directory: Path) -> Exported:
    torch.set_num_threads(1)
    assert main(["export", str(checkpoint), "--onnx", str(directory), "--uavs", str(UAVS), "--quiet"]) == 0
    model, config, _ = model_from_checkpoint(checkpoint)
    return Exported(checkpoint, directory, model.eval(), config, OnnxModel(directory))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Exported:
    """A randomly initialised `tiny-tasks` model (detection, instances, prediction), exported."""
    root = tmp_path_factory.mktemp("tiny-export")
    config = load_config("tiny-tasks")
    torch.manual_seed(0)
    save_checkpoint(root / "tiny.pt", build_model(config).eval(), config)
    return _export(root / "tiny.pt", root / "onnx")


def test_the_export_holds_two_graphs_that_model_json_describes(tiny: Exported) -> None:
    manifest = read_manifest(tiny.directory)
    assert sorted(p.name for p in tiny.directory.iterdir()) == ["model.json", "perceive.onnx", "sense.onnx"]
    assert manifest.uavs == UAVS and manifest.peers == UAVS - 1
    assert manifest.checkpoint["sha256"] == hashlib.sha256(tiny.checkpoint.read_bytes()).hexdigest()
    assert max(manifest.verified.values()) < MAP_TOLERANCE
    dtypes = {
        onnx.TensorProto.FLOAT: "float32",
        onnx.TensorProto.INT64: "int64",
        onnx.TensorProto.BOOL: "bool",
    }
    for spec in (manifest.graphs.sense, manifest.graphs.perceive):
        graph = onnx.load(tiny.directory / spec.file)
        # Each node names its module (a profile's stages) and nothing of the checkout that exported it.
        assert {entry.key for node in graph.graph.node for entry in node.metadata_props} == {NAME_SCOPES}
        assert str(Path(rsdfm.__file__).parent).encode() not in (tiny.directory / spec.file).read_bytes()
        assert {entry.domain: entry.version for entry in graph.opset_import}[""] == manifest.opset >= 17
        for declared, values in ((spec.inputs, graph.graph.input), (spec.outputs, graph.graph.output)):
            found = [
                (
                    value.name,
                    dtypes[value.type.tensor_type.elem_type],
                    tuple(d.dim_param or d.dim_value for d in value.type.tensor_type.shape.dim),
                )
                for value in values
            ]
            assert found == [(s.name, s.dtype, s.shape) for s in declared]
    config = tiny.model.config
    channels, (rows, cols), window = config.channels, tiny.model.grid.shape, tiny.model.window
    coarse = (-(-rows // window), -(-cols // window))
    perceive = {s.name: s.shape for s in manifest.graphs.perceive.inputs}
    assert perceive == {
        "bev": (1, channels, rows, cols),
        "peer.high": (UAVS - 1, channels // 2, rows, cols),
        "peer.low": (UAVS - 1, channels // 2, *coarse),
        "peer.arrived": (UAVS - 1,),
        "past": (1, channels, rows, cols),  # tiny-tasks sees 1 past keyframe
        "past.valid": (1,),
    }
    assert [s.shape for s in manifest.graphs.sense.inputs][1:] == [("points",)] * 3
    assert json.loads((tiny.directory / "model.json").read_text())["config"] == tiny.config.to_dict()


def test_onnxruntime_computes_the_maps_of_the_demo_scene_as_torch_does(tiny: Exported) -> None:
    _assert_parity(tiny, decoded=False)


@pytest.mark.slow
def test_the_shipped_checkpoint_exported_perceives_the_demo_scene_as_torch_does(
    tmp_path: Path,
) -> None:
    checkpoint = resolve_path(load_session_config("demo").checkpoint)
    _assert_parity(_export(checkpoint, tmp_path / "onnx"), decoded=True)


# --- the parity run ----------------------------------------------------------------------------------


def _demo_samples(exported: Exported) -> list[Sample]:
    session = load_session_config("demo")
    dataset = make_dataset(exported.onnx.config, resolve_path(session.data), session.split)
    return [dataset[index] for index in scene_indices(dataset, session)[:KEYFRAMES]]


def _relative(found: np.ndarray, expected: torch.Tensor) -> float:
    scale = float(expected.abs().max()) or 1.0
    return float(np.abs(found - expected.numpy()).max()) / scale


def _assert_parity(exported: Exported, decoded: bool) -> None:
    """Play the demo scene's first keyframes through torch and onnxruntime, side by side: every UAV senses
    (the same maps), sends its torch maps through the crate (int8 + zstd, as the demo), and perceives what
    arrived, one peer's message lost at keyframe 1, with its own fused history of each backend; with
    ``decoded``, the detections, instances and future instances of both alike too."""
    model, runtime = exported.model, exported.onnx
    session = load_session_config("demo")
    histories: dict[int, list[tuple[torch.Tensor, np.ndarray, tuple[float, ...]]]] = {}
    with torch.no_grad():
        for keyframe, sample in enumerate(_demo_samples(exported)):
            messages, bevs = {}, {}
            for uav in range(UAVS):
                image, intrinsics = sample.images[uav], sample.intrinsics[uav]
                cam_to_world, pose = sample.cam_to_world[uav], sample.ground_pose[uav]
                bev = model.encode_view(image[None], intrinsics[None], cam_to_world[None], pose[None])
                sent = model.compress(bev)
                found = runtime.sense(image.numpy(), intrinsics.numpy(), cam_to_world.numpy(), pose.numpy())
                assert set(found) == {"bev", *sent}
                for name, value in {"bev": bev, **sent}.items():
                    assert _relative(found[name], value[0]) < MAP_TOLERANCE, (keyframe, uav, name)
                header = codec.Header(
                    sender=uav + 1,
                    seq=keyframe,
                    stamp_ns=sample.timestamp_us * 1000,
                    pose=tuple(pose.double().tolist()),
                    altitude=float(sample.altitude[uav]),
                    grid=model.grid.as_tuple(),
                    window=model.window,
                )
                maps = {name: value[0].numpy() for name, value in sent.items()}
                messages[uav] = codec.encode(maps, header, quant=session.quant, zstd_level=session.zstd_level)
                bevs[uav] = (bev, found["bev"])
            lost = (keyframe + 2) % UAVS if keyframe == 1 else None
            for ego in range(UAVS):
                pose = tuple(sample.ground_pose[ego].double().tolist())
                peers = [p for p in range(UAVS) if p not in (ego, lost)]
                received = [exchange.receive(messages[p], pose) for p in peers]
                history = histories.setdefault(ego, [])
                _assert_perceived_alike(model, runtime, bevs[ego], pose, received, history, decoded)


def _assert_perceived_alike(
    model: RSDFM,
    runtime: OnnxModel,
    bevs: tuple[torch.Tensor, np.ndarray],
    pose: tuple[float, ...],
    received: list[dict[str, torch.Tensor]],
    history: list[tuple[torch.Tensor, np.ndarray, tuple[float, ...]]],
    decoded: bool,
) -> None:
    """One ego's keyframe through both backends; ``history`` holds its earlier fused BEVs (torch, onnx,
    pose) and gains this keyframe's."""
    torch_bev, onnx_bev = bevs
    fused = model.fuse(torch_bev, received)
    expected = {"fused": fused, **model.heads(fused)}
    window = [(past, past_pose) for past, _, past_pose in history] + [(fused, pose)]
    expected |= model.predict(temporal_input(window, model.past_frames, model.grid))
    past = [
        codec.warp(onnx_past, past_pose, pose, model.grid.as_tuple()) for _, onnx_past, past_pose in history
    ]
    found = runtime.perceive(onnx_bev, [{k: v[0].numpy() for k, v in m.items()} for m in received], past)
    assert set(found) == set(expected)
    for name, maps in expected.items():
        assert _relative(found[name], maps[0]) < MAP_TOLERANCE, name
    history.append((fused, found["fused"], pose))
    if decoded:
        _assert_decoded_alike(model, expected, {name: torch.from_numpy(v)[None] for name, v in found.items()})


def _assert_decoded_alike(
    model: RSDFM, expected: dict[str, torch.Tensor], found: dict[str, torch.Tensor]
) -> None:
    """Every detection's score within 1e-4 and box (corners, bottom and top) within 1 cm; instance and
    future maps identical.

    A detection within the score tolerance of where the decoding cuts (the score threshold, or the
    lowest score kept when ``max_detections`` is reached) may be kept by one backend and not the other:
    those are not compared; every other must be in both.
    """
    (want,), (got,) = model.decode_detections(expected), model.decode_detections(found)
    config = model.config.head
    full = len(want["scores"]) == config.max_detections
    cut = float(want["scores"].min()) if full else config.score_threshold
    want, got = (_above(detections, cut + SCORE_TOLERANCE) for detections in (want, got))
    assert len(want["scores"]) > 0
    assert len(got["scores"]) == len(want["scores"])
    got = {name: values[_nearest(got, want)] for name, values in got.items()}
    assert torch.equal(got["labels"], want["labels"])
    torch.testing.assert_close(got["scores"], want["scores"], atol=SCORE_TOLERANCE, rtol=0)
    np.testing.assert_allclose(_box_points(got["boxes"]), _box_points(want["boxes"]), atol=0.01, rtol=0)
    want_instances, got_instances = model.decode_instances(expected), model.decode_instances(found)
    assert int(want_instances[0].ids.max()) > 0
    assert torch.equal(got_instances[0].ids, want_instances[0].ids)
    future = model.decode_future(expected, want_instances)
    assert torch.equal(model.decode_future(found, got_instances), future)


def _above(detections: dict[str, torch.Tensor], score: float) -> dict[str, torch.Tensor]:
    return {name: values[detections["scores"] > score] for name, values in detections.items()}


def _nearest(found: dict[str, torch.Tensor], expected: dict[str, torch.Tensor]) -> torch.Tensor:
    """For each expected detection the index of the found one of its class with the nearest centre, each
    found one chosen once (the order of nearly equal scores is not compared)."""
    distance = torch.cdist(expected["boxes"][:, :2].double(), found["boxes"][:, :2].double())
    distance[expected["labels"][:, None] != found["labels"][None, :]] = float("inf")
    nearest = distance.argmin(dim=1)
    assert len(set(nearest.tolist())) == len(nearest), "two detections matched the same one"
    return nearest


def _box_points(boxes: torch.Tensor) -> np.ndarray:
    """``[K, 10]`` the ground corners (x, y) of boxes ``[K, 9]`` and their bottom and top heights."""
    b = boxes.double().numpy()
    corners = box_corners_xy(b[:, :2], b[:, 4], b[:, 3], b[:, 6]).reshape(len(b), 8)
    return np.concatenate([corners, b[:, 2:3] - b[:, 5:6] / 2, b[:, 2:3] + b[:, 5:6] / 2], axis=1)
