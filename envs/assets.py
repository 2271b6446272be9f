"""Where ManiSkill finds the Bridge assets (``$MS_ASSET_DIR/data``), resolved once before ManiSkill is imported, and
which copy they are.

Order: an explicit ``MS_ASSET_DIR``, which must hold the needed files (a folder the user names is never silently
replaced by another); else the offline copy ``../shared/maniskill-assets`` next to the repository (or
``$SIMPLER_SHARED/maniskill-assets``); else ManiSkill's default ``~/.maniskill`` when it already holds them; else
ManiSkill's own downloader, run non-interactively (``-y``) so it can never block on a prompt.

A run records the copy, not how it was found: its folder, a fingerprint of the files the tasks load, and whether it
is the offline stand-in copy (flat box tables, an untextured eggplant) or the official download.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from dataclasses import dataclass
from functools import cache
from pathlib import Path

from simpler_scale.core.errors import UserError

REPO_ROOT = Path(__file__).resolve().parents[1]
DOWNLOAD_IDS = ("bridge_v2_real2sim", "widowx250s")

_BRIDGE = "tasks/bridge_v2_real2sim_dataset"
_MODELS = ("bridge_spoon_generated_modified", "table_cloth_generated_shorter", "bridge_carrot_generated_modified",
           "bridge_plate_objaverse_larger", "baked_green_cube_3cm", "baked_yellow_cube_3cm", "eggplant",
           "dummy_sink_target_plane", "sink")
REQUIRED_FILES: tuple[str, ...] = (
    "robots/widowx/wx250s.urdf",
    "robots/widowx/wx250s.srdf",
    f"{_BRIDGE}/custom/info_bridge_custom_v0.json",
    f"{_BRIDGE}/custom/info_bridge_custom_baked_tex_v0.json",
    f"{_BRIDGE}/real_inpainting/bridge_real_eval_1.png",
    f"{_BRIDGE}/real_inpainting/bridge_sink.png",
    f"{_BRIDGE}/stages/bridge_table_1_v1.glb",
    f"{_BRIDGE}/stages/bridge_table_1_v2.glb",
    *(f"{_BRIDGE}/custom/models/{model}/collision.obj" for model in _MODELS),
)
"""Files under ``<asset dir>/data`` the four tasks load (each model also needs a visual mesh, checked separately)."""

_VISUAL_MESHES = ("textured.obj", "textured.dae", "textured.glb")
STAND_IN_STAGES = {
    "60ccfb8f731260f501b8da64ee23fc6adff05194bb559c1b606d232efd465bde",  # bridge_table_1_v1.glb, flat box at 0.87 m
    "b97648b5095c2017ca0a4ccbcb7cb1ceab194a8734084ec8cb79a9812a4d2d59",  # bridge_table_1_v2.glb, flat box at 0.85 m
}
"""SHA-256 of the offline copy's table stand-ins (see ``../shared/maniskill-assets/README.md``)."""
FINGERPRINT_LENGTH = 16


class AssetsNotFoundError(UserError, FileNotFoundError):
    """The Bridge assets are in none of the places we look, and could not be downloaded."""


@dataclass(frozen=True)
class AssetDir:
    """The folder given to ManiSkill as ``MS_ASSET_DIR`` and what identifies the copy (recorded with every run)."""

    path: Path
    fingerprint: str  # SHA-256 (first 16 hex digits) over the names and contents of the files the tasks load
    kind: str  # "stand-in" (the offline copy's tables / untextured eggplant) or "official"

    @property
    def source(self) -> str:
        """The ``asset_source`` column: e.g. ``stand-in sha256:1a2b3c4d5e6f7a8b /work/shared/maniskill-assets``."""
        return f"{self.kind} sha256:{self.fingerprint} {self.path}"


def missing_files(asset_dir: Path) -> list[str]:
    """The required files (relative to ``asset_dir/data``) that ``asset_dir`` lacks."""
    data = Path(asset_dir) / "data"
    missing = [name for name in REQUIRED_FILES if not (data / name).is_file()]
    for model in _MODELS:
        model_dir = data / _BRIDGE / "custom/models" / model
        if not any((model_dir / mesh).is_file() for mesh in _VISUAL_MESHES):
            missing.append(f"{_BRIDGE}/custom/models/{model}/textured.(obj|dae|glb)")
    return missing


def _loaded_files(asset_dir: Path) -> list[Path]:
    """The files under ``asset_dir/data`` the four tasks load: the required ones and each model's visual mesh."""
    data = asset_dir / "data"
    meshes = [next(path for mesh in _VISUAL_MESHES if (path := data / _BRIDGE / "custom/models" / model / mesh).is_file())
              for model in _MODELS]
    return [*(data / name for name in REQUIRED_FILES), *meshes]


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while block := handle.read(1 << 20):
            digest.update(block)
    return digest.hexdigest()


@cache
def identify(asset_dir: Path) -> AssetDir:
    """The copy at ``asset_dir`` (which holds every required file): its fingerprint and kind."""
    asset_dir = Path(asset_dir).resolve()
    files = _loaded_files(asset_dir)
    digests = {path: _sha256(path) for path in files}
    fingerprint = hashlib.sha256("".join(f"{path.relative_to(asset_dir).as_posix()}\0{digest}\n"
                                         for path, digest in digests.items()).encode()).hexdigest()
    eggplant = asset_dir / "data" / _BRIDGE / "custom/models/eggplant"
    stand_in = any(digests[asset_dir / "data" / _BRIDGE / "stages" / stage] in STAND_IN_STAGES
                   for stage in ("bridge_table_1_v1.glb", "bridge_table_1_v2.glb")) or (
        (eggplant / "textured.obj").is_file()
        and digests.get(eggplant / "textured.obj") == digests[eggplant / "collision.obj"])
    return AssetDir(asset_dir, fingerprint[:FINGERPRINT_LENGTH], "stand-in" if stand_in else "official")


def shared_asset_dir() -> Path:
    """The offline copy: ``$SIMPLER_SHARED/maniskill-assets``, else ``<repo>/../shared/maniskill-assets``."""
    shared = Path(os.environ.get("SIMPLER_SHARED", REPO_ROOT.parent / "shared"))
    return shared / "maniskill-assets"


def maniskill_default_dir() -> Path:
    return Path.home() / ".maniskill"


def download_command(target: Path) -> str:
    return " && ".join(f"MS_ASSET_DIR={target} python -m mani_skill.utils.download_asset {uid} -y"
                       for uid in DOWNLOAD_IDS)


def resolve_asset_dir(allow_download: bool = True) -> AssetDir:
    """The first place in the documented order that holds every required file (downloading as the last resort).

    An explicit ``MS_ASSET_DIR`` that lacks files is an error: the user named that folder."""
    explicit = os.environ.get("MS_ASSET_DIR")
    if explicit:
        lacking = missing_files(Path(explicit))
        if lacking:
            raise AssetsNotFoundError(
                f"MS_ASSET_DIR={explicit} lacks {len(lacking)} of the Bridge asset files under data/ (e.g. "
                f"{', '.join(lacking[:3])}); point it at a complete copy, download them there with "
                f"`{download_command(Path(explicit))}`, or unset it to use the offline copy {shared_asset_dir()}")
        return identify(Path(explicit))
    candidates = [(shared_asset_dir(), "shared offline copy"), (maniskill_default_dir(), "ManiSkill default")]
    for path, _ in candidates:
        if path.is_dir() and not missing_files(path):
            return identify(path)

    target = maniskill_default_dir()
    if allow_download and _download(target) and not missing_files(target):
        return identify(target)
    searched = "\n".join(f"  {path} ({source})" for path, source in candidates)
    lacking = missing_files(target)
    raise AssetsNotFoundError(
        "the ManiSkill Bridge assets were not found. Searched:\n"
        f"{searched}\n"
        f"{target} lacks {len(lacking)} required file(s) under data/, e.g. {', '.join(lacking[:4])}.\n"
        f"Download them (online) with:\n  {download_command(target)}\n"
        "or set MS_ASSET_DIR to a folder that holds them (ManiSkill reads $MS_ASSET_DIR/data)."
    )


def _download(target: Path) -> bool:
    """Runs ManiSkill's downloader for the Bridge assets into ``target``; False when any download fails."""
    env = dict(os.environ, MS_ASSET_DIR=str(target))
    for uid in DOWNLOAD_IDS:
        result = subprocess.run([sys.executable, "-m", "mani_skill.utils.download_asset", uid, "-y"],
                                env=env, stdin=subprocess.DEVNULL, check=False)
        if result.returncode != 0:
            return False
    return True
