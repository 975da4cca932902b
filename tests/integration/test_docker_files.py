"""No Docker engine runs here, so the image is checked statically: every file the
Dockerfile copies from the build context exists, and it installs through scripts/setup.sh
(the path the tests exercise), not a separate one."""
import glob
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
DOCKERFILE = ROOT / "docker" / "Dockerfile"


def _copies():
    for line in DOCKERFILE.read_text().splitlines():
        m = re.match(r"\s*COPY\s+(.*)$", line)
        if m and "--from=" not in m.group(1):
            *sources, _dest = m.group(1).split()
            yield from sources


def test_every_copied_file_exists():
    sources = list(_copies())
    assert sources, "the Dockerfile copies nothing?"
    missing = [s for s in sources if not glob.glob(str(ROOT / s))]
    assert not missing, f"Dockerfile copies missing files: {missing}"


def test_installs_with_the_tested_setup_script():
    text = DOCKERFILE.read_text()
    assert "RUN bash scripts/setup.sh" in text
    compose = (ROOT / "docker" / "compose.yaml").read_text()
    assert "dockerfile: docker/Dockerfile" in compose
