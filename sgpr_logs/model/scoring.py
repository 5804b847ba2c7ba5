"""All-pairs scoring of cached graph vectors as blocked matrix products.

Only the tensor network and the two fully connected layers see both graphs. For a block of
queries Q (b1 x F) and database vectors D (b2 x F):

    bilinear[i, t, j] = Q_i^T W[:, :, t] D_j   = ((Q W) reshaped (b1*T, F)) @ D^T    one matmul
    block[i, t, j]    = V_1 Q_i + V_2 D_j + b                                         broadcast
    hidden[i, k, j]   = ReLU(FC1 @ ReLU(bilinear + block)[i])                         batched matmul
    score[i, j]       = sigmoid(FC2 @ hidden[i])

so memory is bounded by b1 * b2 * T floats and N x M full network passes are never run.
"""

from __future__ import annotations

import numpy as np
import torch

from sgpr_logs.config.constants import PAIR_ORDERS, PairOrder
from sgpr_logs.errors import ModelError
from sgpr_logs.model.network import SGPRNet


def _as_tensor(e: np.ndarray | torch.Tensor) -> torch.Tensor:
    t = torch.as_tensor(e, dtype=torch.float32)
    if t.ndim != 2:
        raise ModelError(f"embeddings must be a 2-d (N, F) array, got shape {tuple(t.shape)}")
    return t


def pair_logits(net: SGPRNet, hq: torch.Tensor, hd: torch.Tensor) -> torch.Tensor:
    """(b1, b2) pre-sigmoid scores of score(q_i, d_j), as matrix products (differentiable)."""
    tn = net.tensor_network
    f, _, t = tn.weight_matrix.shape
    b1, b2 = hq.shape[0], hd.shape[0]
    # (b1, F) @ (F, F*T) -> (b1, F, T) -> (b1, T, F): row t of query i is Q_i^T W[:, :, t].
    left = (hq @ tn.weight_matrix.reshape(f, f * t)).view(b1, f, t).transpose(1, 2).reshape(b1 * t, f)
    x = (left @ hd.T).view(b1, t, b2)
    vq = hq @ tn.weight_matrix_block[:, :f].T + tn.bias.view(1, -1)  # (b1, T)
    vd = hd @ tn.weight_matrix_block[:, f:].T  # (b2, T)
    x = torch.relu(x + vq.unsqueeze(-1) + vd.T.unsqueeze(0))
    fc1, fc2 = net.fully_connected_first, net.scoring_layer
    hidden = torch.relu(torch.matmul(fc1.weight, x) + fc1.bias.view(1, -1, 1))  # (b1, K, b2)
    return torch.matmul(fc2.weight, hidden).squeeze(1) + fc2.bias  # (b1, b2)


def score_block(net: SGPRNet, hq: torch.Tensor, hd: torch.Tensor) -> torch.Tensor:
    """(b1, b2) scores score(q_i, d_j) of one block."""
    return torch.sigmoid(pair_logits(net, hq, hd))


def _ordered_block(net: SGPRNet, q: torch.Tensor, d: torch.Tensor, order: str) -> torch.Tensor:
    if order == "forward":
        return score_block(net, q, d)
    r = score_block(net, d, q).T
    if order == "reverse":
        return r
    s = score_block(net, q, d)
    if order == "mean":
        return (s + r) * 0.5
    return torch.minimum(s, r) if order == "min" else torch.maximum(s, r)


def score_matrix(
    net: SGPRNet,
    e_q: np.ndarray | torch.Tensor,
    e_d: np.ndarray | torch.Tensor,
    block: int = 1024,
    order: PairOrder = "forward",
) -> np.ndarray:
    """(Nq, Nd) float32 scores of every query vector against every database vector.

    order "forward": S[i, j] = score(q_i, d_j) (the network is not symmetric); "reverse":
    score(d_j, q_i); "mean" / "min" / "max": the two combined.
    """
    if order not in PAIR_ORDERS:
        raise ModelError(f"unknown pair order {order!r}; expected one of {PAIR_ORDERS}")
    if block < 1:
        raise ModelError(f"block size must be positive, got {block}")
    hq, hd = _as_tensor(e_q), _as_tensor(e_d)
    same = hq.shape == hd.shape and hq.data_ptr() == hd.data_ptr()
    if same and order != "forward":  # one set against itself: the reverse order is the transpose
        s = score_matrix(net, hq, hd, block=block, order="forward")
        r = s.T
        if order == "reverse":
            return np.ascontiguousarray(r)
        if order == "mean":
            return ((s + r) * np.float32(0.5)).astype(np.float32)
        return np.minimum(s, r) if order == "min" else np.maximum(s, r)
    out = np.empty((hq.shape[0], hd.shape[0]), dtype=np.float32)
    was_training = net.training
    net.eval()
    try:
        with torch.inference_mode():
            for i in range(0, hq.shape[0], block):
                q = hq[i : i + block]
                for j in range(0, hd.shape[0], block):
                    d = hd[j : j + block]
                    part = _ordered_block(net, q, d, order)
                    out[i : i + block, j : j + block] = part.numpy()
    finally:
        net.train(was_training)
    return out
