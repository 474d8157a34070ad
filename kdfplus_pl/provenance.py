"""What a result depends on beyond its config: the code, the benchmark's generator, the machine.

``results.json`` carries all three at its top level, and so does every trimmed copy that
``kdfplus-report --collect`` keeps, so a table can say what it was measured on and a paired comparison
can refuse to mix trajectories silently (another CPU, thread count or commit trains differently).
"""

from __future__ import annotations

import platform
import subprocess
from pathlib import Path
from typing import Any

PACKAGE_ROOT = Path(__file__).resolve().parent.parent


def code_commit() -> str | None:
    """The git commit of the package's checkout (``<sha>+dirty`` with uncommitted changes to tracked
    files), or None outside a git checkout (an installed wheel)."""

    def git(*args: str) -> str | None:
        try:
            out = subprocess.run(
                ["git", "-C", str(PACKAGE_ROOT), *args], capture_output=True, text=True, timeout=10, check=False
            )
        except (OSError, subprocess.SubprocessError):
            return None
        return out.stdout.strip() if out.returncode == 0 else None

    sha = git("rev-parse", "HEAD")
    if not sha:
        return None
    dirty = git("status", "--porcelain", "--untracked-files=no", "--", "kdfplus_pl", "conf")
    return f"{sha}+dirty" if dirty else sha


def generator_version(manifests: list[dict[str, Any]]) -> int | None:
    """The embedded benchmark's generator version of a protocol's synthetic domains; None for real data.

    Every synthetic domain of one protocol shares it (a store's fingerprint carries it)."""
    versions = {m["source"].get("generator_version") for m in manifests if m["source"].get("kind") == "synthetic"}
    if not versions:
        return None
    if len(versions) > 1:
        raise ValueError(f"the protocol's synthetic domains come from generator versions {sorted(versions)}")
    return int(versions.pop())


def machine_info() -> dict[str, Any]:
    """What the numbers depend on beyond code, seed and data: another CPU or torch thread count rounds
    float32 differently and training follows another trajectory (docs/choices.md). This is the machine that
    wrote results.json; a resumed run may have trained its earlier steps elsewhere. ``cuda_device`` names
    the first GPU present, used or not: the saved config's ``trainer.accelerator`` says which ran."""
    import torch

    cpu = ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), "")
    except OSError:
        pass
    return {
        "cpu": cpu or platform.processor() or platform.machine(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "cuda_device": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
    }
