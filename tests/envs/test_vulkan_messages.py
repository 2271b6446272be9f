"""Which SAPIEN errors become "install software Vulkan" (issue 18): CUDA-interop messages pass through unchanged."""

from __future__ import annotations

import pytest

from envs.vulkan import VulkanUnavailableError, explained_render_failures, is_render_device_failure

CUDA_INTEROP = ("Vulkan Device is not visible to CUDA. You probably need to unset the CUDA_VISIBLE_DEVICES variable. "
                "Or you can try other CUDA_VISIBLE_DEVICES until you find a working one.")
NO_DEVICE = ("failed to find a rendering device", "vk::createInstanceUnique: ErrorIncompatibleDriver",
             "some other Vulkan failure")


@pytest.mark.parametrize("message", [CUDA_INTEROP, 'failed to find device "cuda"', "CUDA error: invalid device"])
def test_cuda_messages_pass_through_unchanged(message):
    original = RuntimeError(message)
    assert not is_render_device_failure(original)
    with pytest.raises(RuntimeError) as raised, explained_render_failures():
        raise original
    assert raised.value is original


@pytest.mark.parametrize("message", NO_DEVICE)
def test_missing_vulkan_still_says_what_to_install(message):
    with pytest.raises(VulkanUnavailableError, match="mesa-vulkan-drivers"), explained_render_failures():
        raise RuntimeError(message)
