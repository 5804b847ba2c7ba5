"""The SG-PR network: the authors' weights give their scores; blocked all-pairs scoring is exact."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import torch

from sgpr_logs.errors import ModelError
from sgpr_logs.model import SGPRModel
from sgpr_logs.model.features import graph_arrays
from sgpr_logs.model.network import NetworkConfig, SGPRNet, count_parameters
from sgpr_logs.model.scoring import score_matrix
from sgpr_logs.model.weights import checkpoint_dict, load_weights, save_checkpoint

# score(a, b) of the authors' implementation on the CPU, their graphs of KITTI 00 frames 0, 3, 250.
REFERENCE = {
    (0, 0): 0.9993492,
    (0, 3): 0.9979774,
    (0, 250): 1.348991e-06,
    (3, 0): 0.9818454,
    (3, 3): 0.9994751,
    (3, 250): 1.471183e-06,
    (250, 0): 2.8918e-05,
    (250, 3): 7.63371e-05,
    (250, 250): 0.9967046,
}


@dataclass(frozen=True)
class Graph:
    """Stand-in with the fields of `SemanticGraph` that the model reads."""

    classes: np.ndarray
    centroids: np.ndarray
    point_counts: np.ndarray
    ground_height: float = float("nan")
    gravity_rotation: np.ndarray = field(default_factory=lambda: np.eye(3))


def authors_graph(path: Path) -> Graph:
    d = json.loads(path.read_text())
    classes = np.asarray(d["nodes"], dtype=np.int64)
    return Graph(classes, np.asarray(d["centers"], dtype=np.float32), np.full(len(classes), 100))


def random_graph(rng: np.random.Generator, k: int) -> Graph:
    return Graph(
        rng.integers(0, 12, k),
        (rng.normal(size=(k, 3)) * [20, 20, 1]).astype(np.float32),
        rng.integers(50, 5000, k),
    )


@pytest.fixture(scope="module")
def reference(shared_data: Path) -> tuple[SGPRModel, dict[int, Graph]]:
    model = SGPRModel.load(shared_data / "sgpr_reference" / "model.pth")
    graphs = {n: authors_graph(shared_data / "sgpr_reference" / "graphs" / f"{n}.json") for n in (0, 3, 250)}
    return model, graphs


def test_parameter_count_matches_the_authors() -> None:
    assert count_parameters(SGPRNet()) == 47_985


def test_authors_weights_load_as_raw(reference: tuple[SGPRModel, dict[int, Graph]]) -> None:
    model, _ = reference
    assert model.kind == "authors"
    assert model.coordinates == "raw"


@pytest.mark.parametrize(("a", "b"), sorted(REFERENCE))
def test_authors_weights_give_their_scores(
    reference: tuple[SGPRModel, dict[int, Graph]], a: int, b: int
) -> None:
    model, graphs = reference
    assert model.score_graphs(graphs[a], graphs[b]) == pytest.approx(REFERENCE[(a, b)], abs=1e-4, rel=1e-3)


def test_full_forward_gives_their_scores(reference: tuple[SGPRModel, dict[int, Graph]]) -> None:
    """The authors' own path (both graphs through the whole network) agrees too."""
    model, graphs = reference
    keys = sorted(REFERENCE)
    xa = [graph_arrays(graphs[a], "raw") for a, _ in keys]
    xb = [graph_arrays(graphs[b], "raw") for _, b in keys]
    with torch.inference_mode():
        s = model.net(
            torch.from_numpy(np.stack([x for x, _ in xa])),
            torch.from_numpy(np.stack([o for _, o in xa])),
            torch.from_numpy(np.stack([x for x, _ in xb])),
            torch.from_numpy(np.stack([o for _, o in xb])),
        ).numpy()
    np.testing.assert_allclose(s, [REFERENCE[k] for k in keys], atol=1e-4)


def test_masking_padding_would_break_the_reference(reference: tuple[SGPRModel, dict[int, Graph]]) -> None:
    """Padding nodes take part in kNN and pooling: dropping them changes the scores."""
    model, graphs = reference
    x, o = graph_arrays(graphs[0], "raw", max_nodes=len(graphs[0].classes))
    y, p = graph_arrays(graphs[3], "raw", max_nodes=len(graphs[3].classes))
    with torch.inference_mode():
        unpadded = model.net.head(
            model.net.embed(torch.from_numpy(x)[None], torch.from_numpy(o)[None]),
            model.net.embed(torch.from_numpy(y)[None], torch.from_numpy(p)[None]),
        ).item()
    assert abs(unpadded - REFERENCE[(0, 3)]) > 1e-3


def random_net(seed: int) -> SGPRNet:
    torch.manual_seed(seed)
    net = SGPRNet()
    with torch.no_grad():  # non-trivial BN statistics, so eval mode differs from identity
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d | torch.nn.BatchNorm1d):
                m.running_mean.uniform_(-0.1, 0.1)
                m.running_var.uniform_(0.8, 1.25)
    return net


@pytest.mark.parametrize("order", ["forward", "reverse", "mean", "min", "max"])
def test_score_matrix_equals_full_pairwise_forward(order: str) -> None:
    check_against_full_forward(SGPRModel(random_net(5), coordinates="raw"), order)


@pytest.mark.parametrize("order", ["forward", "mean"])
def test_score_matrix_equals_full_pairwise_forward_authors_weights(
    reference: tuple[SGPRModel, dict[int, Graph]], order: str
) -> None:
    check_against_full_forward(reference[0], order)


def check_against_full_forward(model: SGPRModel, order: str) -> None:
    rng = np.random.default_rng(5)
    net = model.net
    sizes = [1, 5, 10, 37, 99, 100, 130]  # padding, exactly full and subsampled graphs
    queries = [random_graph(rng, k) for k in sizes]
    database = [random_graph(rng, k) for k in [3, 12, 64, 100, 2]]
    eq, ed = model.embed_graphs(queries), model.embed_graphs(database)
    s = model.score_matrix(eq, ed, block=3, order=order)
    assert s.shape == (len(queries), len(database))
    assert s.dtype == np.float32
    xq = [graph_arrays(g, "raw") for g in queries]
    xd = [graph_arrays(g, "raw") for g in database]
    with torch.inference_mode():
        for i, (x1, o1) in enumerate(xq):
            for j, (x2, o2) in enumerate(xd):
                args = [torch.from_numpy(v)[None] for v in (x1, o1, x2, o2)]
                forward = net(*args).item()
                backward = net(*args[2:], *args[:2]).item()
                expected = {
                    "forward": forward,
                    "mean": (forward + backward) / 2,
                    "max": max(forward, backward),
                    "min": min(forward, backward),
                    "reverse": backward,
                }
                assert s[i, j] == pytest.approx(expected[order], abs=1e-5)
    assert np.ptp(s) > 1e-3  # the check means something only if the scores differ


def test_score_matrix_block_size_does_not_change_scores() -> None:
    rng = np.random.default_rng(1)
    model = SGPRModel(SGPRNet(), coordinates="raw")
    e = model.embed_graphs([random_graph(rng, int(k)) for k in rng.integers(1, 100, 23)])
    np.testing.assert_allclose(
        model.score_matrix(e, e, block=4), model.score_matrix(e, e, block=1024), atol=1e-6
    )


def test_score_matrix_rejects_bad_input() -> None:
    net = SGPRNet()
    with pytest.raises(ModelError):
        score_matrix(net, np.zeros((2, 32)), np.zeros((2, 32)), order="median")  # type: ignore[arg-type]
    with pytest.raises(ModelError):
        score_matrix(net, np.zeros(32), np.zeros((2, 32)))


def test_padding_and_one_hot() -> None:
    g = Graph(
        np.array([0, 11, 5]), np.array([[1, 2, 3], [4, 5, 6], [7, 8, 9]], np.float32), np.array([1, 2, 3])
    )
    xyz, onehot = graph_arrays(g, "raw")
    assert xyz.shape == (100, 3) and onehot.shape == (100, 12)
    np.testing.assert_array_equal(xyz[:3], g.centroids)
    assert not xyz[3:].any() and not onehot[3:].any()
    np.testing.assert_array_equal(onehot[:3].argmax(1), [0, 11, 5])
    assert onehot.sum() == 3


def test_more_than_100_nodes_keeps_the_largest_deterministically() -> None:
    rng = np.random.default_rng(0)
    g = random_graph(rng, 140)
    xyz, _ = graph_arrays(g, "raw")
    keep = np.sort(np.argsort(-g.point_counts, kind="stable")[:100])
    np.testing.assert_array_equal(xyz, g.centroids[keep])
    np.testing.assert_array_equal(graph_arrays(g, "raw")[0], xyz)


def test_gravity_coordinates_undo_tilt_and_sensor_height() -> None:
    """The same scene seen by a tilted sensor at another height gives the same gravity coordinates."""
    rng = np.random.default_rng(2)
    world = rng.normal(size=(20, 3)) * [15, 15, 1]  # gravity frame, z above the ground
    classes = rng.integers(0, 12, 20)
    angle = np.deg2rad(4.0)
    tilt = np.array([[1, 0, 0], [0, np.cos(angle), -np.sin(angle)], [0, np.sin(angle), np.cos(angle)]])
    out = []
    for height, rotation in [(1.73, np.eye(3)), (2.9, tilt)]:
        sensor = (world - [0, 0, height]) @ rotation  # rotation: sensor -> gravity frame
        ground = -height / rotation[2, 2]  # ground z below the sensor along its own z axis
        out.append(
            graph_arrays(Graph(classes, sensor.astype(np.float32), classes, ground, rotation), "gravity")[0]
        )
    np.testing.assert_allclose(out[0][:20], out[1][:20], atol=1e-4)
    np.testing.assert_allclose(out[0][:20], world, atol=1e-4)


def test_checkpoint_round_trip_with_weights_only(tmp_path: Path) -> None:
    torch.manual_seed(3)
    net = SGPRNet(NetworkConfig())
    path = tmp_path / "m.pt"
    save_checkpoint(path, checkpoint_dict(net, "gravity", training={"epoch": 4, "pair_order": "max"}))
    raw = torch.load(path, weights_only=True)
    assert raw["training"]["epoch"] == 4
    loaded = load_weights(path)
    assert loaded.kind == "checkpoint" and loaded.coordinates == "gravity"
    for k, v in net.state_dict().items():
        torch.testing.assert_close(loaded.net.state_dict()[k], v)
    model = SGPRModel.load(path)
    assert model.pair_order == "max"
    assert SGPRModel.load(path, coordinates="raw").coordinates == "raw"


def test_bad_weights_are_model_errors(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match="not found"):
        load_weights(tmp_path / "missing.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a torch file")
    with pytest.raises(ModelError, match="--weights"):
        load_weights(junk)
    wrong = tmp_path / "wrong.pt"
    torch.save({"module.attention.weight_matrix": torch.zeros(16, 16)}, wrong)
    with pytest.raises(ModelError, match="do not fit"):
        load_weights(wrong)


def test_fast_inference_equals_the_edge_form(reference: tuple[SGPRModel, dict[int, Graph]]) -> None:
    """The per-node EdgeConv used in eval mode gives the edge form's embeddings."""
    model = reference[0]
    rng = np.random.default_rng(8)
    graphs = [random_graph(rng, k) for k in (4, 30, 100, 120)] + list(reference[1].values())
    fast = model.embed_graphs(graphs)
    model.net.fast_inference = False
    try:
        exact = model.embed_graphs(graphs)
    finally:
        model.net.fast_inference = True
    np.testing.assert_allclose(fast, exact, rtol=1e-5, atol=1e-4)


def test_per_node_training_layers_equal_the_edge_form() -> None:
    """Training mode: same outputs, gradients and BatchNorm running statistics as the edge form
    (continuous features, so no kNN or max ties decide differently)."""
    import copy

    torch.manual_seed(0)
    fast = SGPRNet().train()
    edge = copy.deepcopy(fast)
    edge.fast_inference = False
    xyz = torch.randn(6, 100, 3) * 10
    feats = torch.rand(6, 100, 12)
    a, b = fast.embed(xyz, feats), edge.embed(xyz, feats)
    torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-3)
    a.square().sum().backward()
    b.square().sum().backward()
    for (name, p), (_, q) in zip(fast.named_parameters(), edge.named_parameters(), strict=True):
        if q.grad is not None:
            torch.testing.assert_close(
                p.grad, q.grad, rtol=1e-3, atol=1e-3 * float(q.grad.abs().max()), msg=name
            )
    for (name, p), (_, q) in zip(fast.named_buffers(), edge.named_buffers(), strict=True):
        torch.testing.assert_close(p, q, rtol=1e-4, atol=1e-4, msg=name)


def test_detection_order_is_the_mean_of_both_orders(reference: tuple[SGPRModel, dict[int, Graph]]) -> None:
    """The score is not symmetric; detection (`order=None`) uses the mean of score(q, d) and score(d, q)."""
    model, graphs = reference
    assert model.pair_order == "mean"
    e = model.embed_graphs([graphs[0], graphs[3], graphs[250]])
    s = model.score_matrix(e[:1], e[1:])
    expected = [(REFERENCE[(0, b)] + REFERENCE[(b, 0)]) / 2 for b in (3, 250)]
    np.testing.assert_allclose(s[0], expected, atol=1e-4)
    forward = model.score_matrix(e, e, order="forward")
    np.testing.assert_allclose(model.score_matrix(e, e), (forward + forward.T) / 2, atol=1e-6)
    assert abs(forward[0, 1] - forward[1, 0]) > 0.01  # the orders really differ on this pair


class _Payload:
    def __reduce__(self):
        return (Path.touch, (Path("/nonexistent-dir/sgpr-logs-payload-ran"),))


def test_a_pickle_as_weights_is_refused_in_one_error_without_torch_warnings(tmp_path: Path) -> None:
    import pickle
    import warnings

    from sgpr_logs.model.weights import load_weights

    evil = tmp_path / "evil.pt"
    evil.write_bytes(pickle.dumps(_Payload(), protocol=4))
    with warnings.catch_warnings(record=True) as escaped:
        warnings.simplefilter("always")
        with pytest.raises(ModelError, match="not a loadable weights file"):
            load_weights(evil)
    assert [str(w.message) for w in escaped] == []  # the one-line error says it all
