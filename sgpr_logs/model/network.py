"""The SG-PR network, layer for layer as the authors' released code builds it.

Parameter names equal the authors' (`kxhit/SG_PR`, `sg_net.py`) without the `module.` prefix that
`DataParallel` adds, so their state dict loads with strict checking. The network is split into
`embed` (one graph -> 32-d vector, cached per keyframe) and `head` (two vectors -> score), so that
all-pairs scoring never re-runs the graph layers (see `scoring.py`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import cast

import torch
from torch import nn

NUM_CLASSES = 12
MAX_NODES = 100


@dataclass(frozen=True)
class NetworkConfig:
    """Sizes of the network (the authors' `config.yml` values by default)."""

    k: int = 10
    filters_1: int = 64
    filters_2: int = 64
    filters_3: int = 32
    tensor_neurons: int = 16
    bottle_neck_neurons: int = 16
    num_classes: int = NUM_CLASSES

    def to_dict(self) -> dict[str, int]:
        return asdict(self)


def knn(x: torch.Tensor, k: int) -> torch.Tensor:
    """Indices (B, N, k) of the k nearest nodes in feature space, the node itself included.

    Same arithmetic as DGCNN's `knn` (negative squared distance, `topk`), so ties resolve alike.
    """
    inner = -2 * torch.matmul(x.transpose(2, 1), x)
    xx = torch.sum(x**2, dim=1, keepdim=True)
    pairwise_distance = -xx - inner - xx.transpose(2, 1)
    return pairwise_distance.topk(k=k, dim=-1)[1]


def graph_feature(x: torch.Tensor, k: int) -> torch.Tensor:
    """Edge features (B, 2C, N, k): [x_j - x_i, x_i] over each node's k nearest neighbours."""
    batch_size, num_dims, num_points = x.shape
    idx = knn(x, k)
    idx = (idx + torch.arange(batch_size, device=x.device).view(-1, 1, 1) * num_points).reshape(-1)
    xt = x.transpose(2, 1).contiguous()
    neighbours = xt.reshape(batch_size * num_points, num_dims)[idx].view(batch_size, num_points, k, num_dims)
    centre = xt.view(batch_size, num_points, 1, num_dims).expand(-1, -1, k, -1)
    return torch.cat((neighbours - centre, centre), dim=3).permute(0, 3, 1, 2)


def gather_neighbours(values: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """values (B, C, N), idx (B, N, k) -> (B, N, k, C): each node's neighbours' values."""
    batch_size, channels, num_points = values.shape
    k = idx.shape[-1]
    flat = (idx + torch.arange(batch_size, device=values.device).view(-1, 1, 1) * num_points).reshape(-1)
    rows = values.transpose(1, 2).reshape(batch_size * num_points, channels)
    return rows[flat].view(batch_size, num_points, k, channels)


def _edge_conv_parts(layer: nn.Sequential) -> tuple[nn.Conv2d, nn.BatchNorm2d, nn.Module]:
    """(conv, bn, act) of a layer built by `_edge_conv`; indexing nn.Sequential is typed as Module only."""
    return cast(nn.Conv2d, layer[0]), cast(nn.BatchNorm2d, layer[1]), layer[2]


def edge_conv_eval(layer: nn.Sequential, x: torch.Tensor, k: int) -> torch.Tensor:
    """An EdgeConv layer in eval mode without materialising the (B, 2C, N, k) edge tensor.

    W [x_j - x_i; x_i] = W1 x_j + (W2 - W1) x_i, so the 1x1 convolution runs once per node, not
    once per edge. Eval-mode BatchNorm is a per-channel affine map and LeakyReLU is increasing, so
    the max over neighbours commutes with both: take the max of W1 x_j where the BN scale is
    positive and the min where it is negative. Same values as the edge form up to rounding.
    """
    conv, bn, act = _edge_conv_parts(layer)
    c_in = x.shape[1]
    w = conv.weight[:, :, 0, 0]
    w1, w2 = w[:, :c_in], w[:, c_in:]
    neighbour = torch.matmul(w1, x)  # (B, C_out, N)
    centre = torch.matmul(w2 - w1, x)  # (B, C_out, N)
    gathered = gather_neighbours(neighbour, knn(x, k))  # (B, N, k, C_out)
    running_mean, running_var = bn.running_mean, bn.running_var
    assert running_mean is not None and running_var is not None  # _edge_conv's BatchNorm2d tracks them
    scale = bn.weight / torch.sqrt(running_var + bn.eps)
    picked = torch.where(scale >= 0, gathered.amax(dim=2), gathered.amin(dim=2))  # (B, N, C_out)
    y = (picked + centre.transpose(1, 2) - running_mean) * scale + bn.bias
    return act(y).transpose(1, 2)


def edge_conv_train(layer: nn.Sequential, x: torch.Tensor, k: int) -> torch.Tensor:
    """An EdgeConv layer in training mode, per node as `edge_conv_eval`, with the same BatchNorm.

    Batch statistics are those of the edge form (over all B x N x k edges, biased variance for
    normalising, unbiased for the running estimate); only the 1x1 convolution moves from edges to
    nodes and the max over neighbours moves before the (monotone) normalisation.
    """
    conv, bn, act = _edge_conv_parts(layer)
    c_in = x.shape[1]
    w = conv.weight[:, :, 0, 0]
    w1, w2 = w[:, :c_in], w[:, c_in:]
    neighbour = torch.matmul(w1, x)  # (B, C_out, N)
    centre = torch.matmul(w2 - w1, x).transpose(1, 2)  # (B, N, C_out)
    gathered = gather_neighbours(neighbour, knn(x, k))  # (B, N, k, C_out)
    edges = gathered + centre.unsqueeze(2)
    n = edges.numel() // edges.shape[-1]
    mean = edges.mean(dim=(0, 1, 2))
    var = edges.var(dim=(0, 1, 2), unbiased=False)
    if bn.track_running_stats and bn.running_mean is not None and bn.running_var is not None:
        with torch.no_grad():
            momentum = 0.1 if bn.momentum is None else bn.momentum
            bn.running_mean.mul_(1 - momentum).add_(mean.detach() * momentum)
            bn.running_var.mul_(1 - momentum).add_(var.detach() * (momentum * n / max(n - 1, 1)))
            if bn.num_batches_tracked is not None:
                bn.num_batches_tracked.add_(1)
    scale = bn.weight / torch.sqrt(var + bn.eps)
    picked = torch.where(scale >= 0, gathered.max(dim=2)[0], gathered.min(dim=2)[0])
    y = (picked + centre - mean) * scale + bn.bias
    return act(y).transpose(1, 2)


def _edge_conv(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, kernel_size=1, bias=False),
        nn.BatchNorm2d(c_out),
        nn.LeakyReLU(negative_slope=0.2),
    )


class AttentionModule(nn.Module):
    """Attention pooling: c = tanh(mean_n(u_n W)), h = sum_n sigmoid(u_n . c) u_n."""

    def __init__(self, filters: int) -> None:
        super().__init__()
        self.weight_matrix = nn.Parameter(torch.empty(filters, filters))
        nn.init.xavier_uniform_(self.weight_matrix)

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        """u: (B, N, F) node features -> (B, F) graph vector."""
        context = torch.tanh(torch.mean(torch.matmul(u, self.weight_matrix), dim=1))  # (B, F)
        weights = torch.sigmoid(torch.matmul(u, context.unsqueeze(-1)))  # (B, N, 1)
        return torch.matmul(u.transpose(1, 2), weights).squeeze(-1)


class TensorNetworkModule(nn.Module):
    """Neural tensor network: ReLU(h1^T W[t] h2 + V [h1; h2] + b) for each of T slices."""

    def __init__(self, filters: int, tensor_neurons: int) -> None:
        super().__init__()
        self.weight_matrix = nn.Parameter(torch.empty(filters, filters, tensor_neurons))
        self.weight_matrix_block = nn.Parameter(torch.empty(tensor_neurons, 2 * filters))
        self.bias = nn.Parameter(torch.empty(tensor_neurons, 1))
        nn.init.xavier_uniform_(self.weight_matrix)
        nn.init.xavier_uniform_(self.weight_matrix_block)
        nn.init.xavier_uniform_(self.bias)

    def forward(self, h1: torch.Tensor, h2: torch.Tensor) -> torch.Tensor:
        """h1, h2: (B, F) -> (B, T)."""
        bilinear = torch.einsum("bf,fgt,bg->bt", h1, self.weight_matrix, h2)
        block = torch.cat((h1, h2), dim=1) @ self.weight_matrix_block.T
        return torch.relu(bilinear + block + self.bias.view(1, -1))


class SGPRNet(nn.Module):
    """SG-PR: two EdgeConv branches (centroids, one-hot classes), attention pooling, tensor head."""

    def __init__(self, config: NetworkConfig | None = None) -> None:
        super().__init__()
        self.config = config or NetworkConfig()
        # The per-node form of EdgeConv (`edge_conv_eval`, `edge_conv_train`); False: the edge form.
        self.fast_inference = True
        c = self.config
        self.attention = AttentionModule(c.filters_3)
        self.tensor_network = TensorNetworkModule(c.filters_3, c.tensor_neurons)
        self.fully_connected_first = nn.Linear(c.tensor_neurons, c.bottle_neck_neurons)
        self.scoring_layer = nn.Linear(c.bottle_neck_neurons, 1)
        self.dgcnn_s_conv1 = _edge_conv(3 * 2, c.filters_1)
        self.dgcnn_f_conv1 = _edge_conv(c.num_classes * 2, c.filters_1)
        self.dgcnn_s_conv2 = _edge_conv(c.filters_1 * 2, c.filters_2)
        self.dgcnn_f_conv2 = _edge_conv(c.filters_1 * 2, c.filters_2)
        self.dgcnn_s_conv3 = _edge_conv(c.filters_2 * 2, c.filters_3)
        self.dgcnn_f_conv3 = _edge_conv(c.filters_2 * 2, c.filters_3)
        self.dgcnn_conv_end = nn.Sequential(
            nn.Conv1d(c.filters_3 * 2, c.filters_3, kernel_size=1, bias=False),
            nn.BatchNorm1d(c.filters_3),
            nn.LeakyReLU(negative_slope=0.2),
        )

    def _branch(self, x: torch.Tensor, layers: tuple[nn.Sequential, ...]) -> torch.Tensor:
        for layer in layers:
            if not self.fast_inference:
                x = layer(graph_feature(x, self.config.k)).max(dim=-1)[0]
            elif self.training:
                x = edge_conv_train(layer, x, self.config.k)
            else:
                x = edge_conv_eval(layer, x, self.config.k)
        return x

    def node_features(self, xyz: torch.Tensor, onehot: torch.Tensor) -> torch.Tensor:
        """xyz (B, N, 3), onehot (B, N, C) -> node features (B, N, 32)."""
        s = self._branch(xyz.transpose(1, 2), (self.dgcnn_s_conv1, self.dgcnn_s_conv2, self.dgcnn_s_conv3))
        f = self._branch(onehot.transpose(1, 2), (self.dgcnn_f_conv1, self.dgcnn_f_conv2, self.dgcnn_f_conv3))
        return self.dgcnn_conv_end(torch.cat((s, f), dim=1)).transpose(1, 2)

    def embed(self, xyz: torch.Tensor, onehot: torch.Tensor) -> torch.Tensor:
        """Graph vectors (B, 32): everything of the network that depends on one graph only."""
        return self.attention(self.node_features(xyz, onehot))

    def head(self, h1: torch.Tensor, h2: torch.Tensor) -> torch.Tensor:
        """Scores (B,) in [0, 1] of graph vector pairs; not symmetric in its arguments."""
        t = self.tensor_network(h1, h2)
        hidden = torch.relu(self.fully_connected_first(t))
        return torch.sigmoid(self.scoring_layer(hidden)).squeeze(-1)

    def forward(
        self, xyz_1: torch.Tensor, onehot_1: torch.Tensor, xyz_2: torch.Tensor, onehot_2: torch.Tensor
    ) -> torch.Tensor:
        """The full pairwise pass, as the authors run it (used for training and as a reference)."""
        return self.head(self.embed(xyz_1, onehot_1), self.embed(xyz_2, onehot_2))


def count_parameters(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters() if p.requires_grad)
