"""The usual torch formulation of rigid KPConv (KPConv-PyTorch / GeoTransformer): the oracle for the tests
and the baseline of the benchmark. It gathers ``[M, H, K, 3]`` offsets and ``[M, H, C]`` features."""

from __future__ import annotations

import torch


def kpconv_reference(q_points, s_points, neighbors, features, kernel_points, weights, sigma, normalize=None):
    n = s_points.shape[0]
    pad_point = torch.full_like(s_points[:1], 1e6) if n else s_points.new_full((1, 3), 1e6)
    s_pad = torch.cat([s_points, pad_point])
    f_pad = torch.cat([features, torch.zeros_like(features[:1]) if n else features.new_zeros(1, features.shape[1])])
    offsets = s_pad[neighbors] - q_points[:, None, :]  # [M, H, 3]
    differences = offsets[:, :, None, :] - kernel_points  # [M, H, K, 3]
    influence = torch.clamp(1.0 - torch.sqrt((differences**2).sum(-1)) / sigma, min=0.0)  # [M, H, K]
    gathered = f_pad[neighbors]  # [M, H, C]
    aggregated = torch.matmul(influence.transpose(1, 2), gathered)  # [M, K, C]
    k, c_in, c_out = weights.shape
    out = aggregated.reshape(-1, k * c_in) @ weights.reshape(k * c_in, c_out)
    if normalize == "valid":
        counts = (neighbors < n).sum(1)
    elif normalize == "positive":
        counts = (gathered.sum(-1) > 0).sum(1)
    else:
        return out
    return out / counts.clamp(min=1).unsqueeze(1).to(out.dtype)
