"""One clear error when SAPIEN finds no Vulkan device (CPU machines render through Mesa's lavapipe).

SAPIEN's own messages are cryptic: bookworm's Mesa 22.3 lavapipe gives "failed to find a rendering device", a
machine without any Vulkan driver gives "vk::createInstanceUnique: ErrorIncompatibleDriver".
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

from simpler_scale.core.errors import UserError

_SAPIEN_RENDER_FAILURES = ("failed to find a rendering device", "errorincompatibledriver", "vk::createinstance",
                           "vulkan")


class VulkanUnavailableError(UserError, RuntimeError):
    """No usable Vulkan device for SAPIEN's renderer."""


def debian_codename(os_release: Path = Path("/etc/os-release")) -> str | None:
    try:
        fields = dict(line.split("=", 1) for line in os_release.read_text().splitlines() if "=" in line)
    except OSError:
        return None
    return fields.get("VERSION_CODENAME", "").strip('"') or None


def install_hint(codename: str | None) -> str:
    """What to install for software Vulkan on this machine (Mesa >= 23 lavapipe; bookworm needs its backports)."""
    if codename == "bookworm":
        return ("apt-get install -t bookworm-backports mesa-vulkan-drivers libvulkan1  "
                "(bookworm's own Mesa 22.3 lavapipe cannot render for SAPIEN; add 'bookworm-backports' to the Suites "
                "of your existing Debian apt source first, as scripts/setup.sh does)")
    return "apt-get install mesa-vulkan-drivers libvulkan1  (Mesa >= 23 lavapipe; a GPU machine needs its Vulkan driver)"


_CUDA_MARKER = "cuda"
"""SAPIEN's CUDA-interop failures (e.g. "Vulkan Device is not visible to CUDA. You probably need to unset the
CUDA_VISIBLE_DEVICES variable…") mention Vulkan too, but installing Mesa cannot fix them and SAPIEN's own advice is
right: they pass through unchanged."""


def is_render_device_failure(error: BaseException) -> bool:
    """Whether ``error`` is SAPIEN finding no usable Vulkan device (software Vulkan would fix it)."""
    message = str(error).lower()
    return (isinstance(error, RuntimeError) and _CUDA_MARKER not in message
            and any(pattern in message for pattern in _SAPIEN_RENDER_FAILURES))


@contextlib.contextmanager
def explained_render_failures() -> Iterator[None]:
    """Turns SAPIEN's render-device failures raised inside the block into VulkanUnavailableError."""
    try:
        yield
    except RuntimeError as error:
        if not is_render_device_failure(error):
            raise
        raise VulkanUnavailableError(
            f"SAPIEN found no Vulkan rendering device ({error}). Install software Vulkan: "
            f"{install_hint(debian_codename())}"
        ) from error
