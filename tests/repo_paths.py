"""Where the suite finds the repository and the read-only shared/ folder beside it (CI clones the
repository next to shared/), whatever subfolder of tests/ a test lives in."""

from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DIR = REPO_ROOT.parent / "shared"
NATNET_FIXTURES = SHARED_DIR / "fixtures" / "natnet"
