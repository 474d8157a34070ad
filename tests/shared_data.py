"""Where the real LiDAR samples live: ../shared/data beside the project, never inside it."""

from pathlib import Path

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
KITTI_DIR = SHARED / "scancontext_kitti00" / "sample_data" / "KITTI" / "00" / "velodyne"
NCLT_DIR = SHARED / "scancontext_kitti00" / "sample_data" / "NCLT" / "2012-01-15" / "velodyne_sync"
SSC_DIR = SHARED / "ssc_kitti_pair" / "data"
