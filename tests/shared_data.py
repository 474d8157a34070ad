"""Where the real LiDAR samples live: ../shared/data beside the project, never inside it."""

from pathlib import Path

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
KITTI_DIR = SHARED / "scancontext_kitti00" / "sample_data" / "KITTI" / "00" / "velodyne"
NCLT_DIR = SHARED / "scancontext_kitti00" / "sample_data" / "NCLT" / "2012-01-15" / "velodyne_sync"
SSC_DIR = SHARED / "ssc_kitti_pair" / "data"

# Every skip of a real-sample test names this, so the guard below can tell them from other skips.
SKIP_MARK = "shared/data"


def skipped_real_samples(reports, shared_present: bool) -> list[str]:
    """Node ids of real-sample tests that were skipped although ../shared/data is there (a broken path,
    a renamed file): conftest turns any into a failed run, so CI cannot go green without them."""
    if not shared_present:
        return []
    out = []
    for r in reports:
        reason = r.longrepr[-1] if isinstance(r.longrepr, tuple) else str(r.longrepr)
        if r.skipped and SKIP_MARK in str(reason):
            out.append(r.nodeid)
    return out
