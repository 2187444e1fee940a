"""The torch -> Warp views (``kdd_warp._warp.to_warp``): zero-copy, the dtype checked against the tensor."""

import numpy as np
import pytest
import torch
import warp as wp

from kdd_warp import _warp

wp.set_module_options({"enable_backward": False})


@wp.kernel
def _double_vec3(points: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    points[i] = points[i] * 2.0


@pytest.mark.parametrize(("dtype", "warp_dtype", "trailing"), [
    (torch.float32, None, ()), (torch.float64, None, ()), (torch.int32, None, ()), (torch.int64, None, ()),
    (torch.float32, wp.vec3, (3,)), (torch.float64, wp.vec3d, (3,)), (torch.int64, wp.vec3l, (3,)),
    (torch.float64, wp.mat33d, (3, 3)), (torch.float64, wp.mat44d, (4, 4)),
])
def test_view_matches_from_torch(device, dtype, warp_dtype, trailing):
    t = (torch.arange(5 * 7 * max(1, int(np.prod(trailing))), device=device) % 97).to(dtype)
    t = t.reshape(35, *trailing) if trailing else t.reshape(5, 7)
    view, reference = _warp.to_warp(t, warp_dtype), wp.from_torch(t, dtype=warp_dtype)
    assert (view.ptr, view.shape, view.strides, view.dtype, view.device) == (
        reference.ptr, reference.shape, reference.strides, reference.dtype, reference.device)
    np.testing.assert_array_equal(view.numpy(), reference.numpy())


def test_view_shares_memory_and_keeps_a_copy_alive(device):
    t = torch.arange(12, dtype=torch.float32, device=device).reshape(4, 3)
    view = _warp.to_warp(t, wp.vec3)
    wp.launch(_double_vec3, 4, inputs=[view], device=_warp.device_of(t))
    wp.synchronize_device(_warp.device_of(t))
    torch.testing.assert_close(t, 2.0 * torch.arange(12, dtype=torch.float32, device=device).reshape(4, 3))
    strided = torch.arange(24, dtype=torch.float32, device=device).reshape(4, 6)[:, ::2]  # not contiguous
    view = _warp.to_warp(strided, wp.vec3)
    del strided
    np.testing.assert_array_equal(view.numpy(), np.arange(24, dtype=np.float32).reshape(4, 6)[:, ::2])


def test_empty_and_single_vector(device):
    assert _warp.to_warp(torch.empty((0, 3), device=device), wp.vec3).shape == (0,)
    assert _warp.to_warp(torch.ones(3, device=device), wp.vec3).shape == (1,)


@pytest.mark.parametrize(("shape", "dtype", "warp_dtype"), [
    ((4, 3), torch.float64, wp.vec3),  # the scalar types differ
    ((4, 3), torch.float32, wp.vec3d),
    ((4, 4), torch.float32, wp.vec3),  # the trailing dimension is not the vector's
    ((4, 3, 3), torch.float64, wp.mat44d),
    ((4,), torch.int32, wp.int64),
])
def test_wrong_dtype_is_a_clear_error(shape, dtype, warp_dtype):
    with pytest.raises(TypeError, match="is not an array of"):
        _warp.to_warp(torch.zeros(shape, dtype=dtype), warp_dtype)


def test_unsupported_tensor_dtype_is_a_clear_error():
    with pytest.raises(TypeError, match="has no Warp view"):
        _warp.to_warp(torch.zeros((4, 3), dtype=torch.float16))
