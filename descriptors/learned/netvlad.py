"""NetVLAD aggregation (Arandjelović et al., 2016), shared by TriLoc-NetVLAD and IS-CAT.

Local features ``(B, D, N)`` are softly assigned to ``K`` learned cluster centres; each
cluster sums the residuals of its features to the centre, weighted by the assignment. The
``(K, D)`` residual matrix is normalized per cluster (intra-normalization), flattened and
L2-normalized into the ``K * D`` global descriptor. ``initialize`` seeds the centres and the
assignment from k-means (faiss) on features of training places, as the original does.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F


class NetVLAD(nn.Module):
    def __init__(self, clusters: int, dim: int, alpha: float = 10.0) -> None:
        super().__init__()
        self.clusters, self.dim, self.alpha = clusters, dim, alpha
        self.centres = nn.Parameter(torch.randn(clusters, dim) * 0.1)
        self.assignment = nn.Conv1d(dim, clusters, kernel_size=1, bias=True)

    @property
    def output_dim(self) -> int:
        return self.clusters * self.dim

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """``(B, D, N)`` local features (a feature map may be flattened to ``N = H * W``)
        -> ``(B, K * D)`` unit-length descriptors."""
        features = F.normalize(features, dim=1)
        soft = F.softmax(self.assignment(features), dim=1)  # (B, K, N)
        # sum_i a_k(x_i) (x_i - c_k) = sum_i a_k(x_i) x_i - c_k sum_i a_k(x_i)
        weighted = torch.einsum("bkn,bdn->bkd", soft, features)
        residuals = weighted - soft.sum(dim=2).unsqueeze(2) * self.centres.unsqueeze(0)
        residuals = F.normalize(residuals, dim=2)
        return F.normalize(residuals.flatten(1), dim=1)

    @torch.no_grad()
    def initialize(self, features: np.ndarray, seed: int = 0) -> None:
        """Centres from k-means of ``(M, D)`` sample features; assignment weights
        ``2 alpha c_k`` and biases ``-alpha |c_k|^2`` make the soft assignment start as the
        k-means partition (the original's initialization)."""
        import faiss

        samples = np.ascontiguousarray(features, dtype=np.float32)
        samples /= np.linalg.norm(samples, axis=1, keepdims=True) + 1e-12
        if len(samples) < self.clusters:
            raise ValueError(f"NetVLAD needs at least {self.clusters} features to initialize, got {len(samples)}")
        kmeans = faiss.Kmeans(self.dim, self.clusters, niter=25, seed=seed, verbose=False)
        kmeans.train(samples)
        centres = torch.from_numpy(kmeans.centroids.copy())
        centres = F.normalize(centres, dim=1)
        self.centres.copy_(centres)
        self.assignment.weight.copy_((2.0 * self.alpha * centres).unsqueeze(2))
        self.assignment.bias.copy_(-self.alpha * (centres**2).sum(dim=1))
