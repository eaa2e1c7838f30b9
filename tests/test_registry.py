"""drivers.registry as a scheme table: each line names a module that declares that scheme and opens its URLs;
modules are imported only when a URL asks for them; a new scheme is one module plus one line."""

from __future__ import annotations

import importlib
import subprocess
import sys
from pathlib import Path

import pytest

from drivers import registry
from drivers.base import DriverError, Robot
from drivers.fake import FakeRobot
from drivers.registry import ROBOTS, TRACKERS, Backend, open_robot, open_tracker, scheme_of

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("table, entry", [(ROBOTS, "open_robot"), (TRACKERS, "open_tracker")],
                         ids=["robots", "trackers"])
def test_every_line_names_a_module_that_declares_its_scheme(table: dict[str, Backend], entry: str) -> None:
    for prefix, backend in table.items():
        module = importlib.import_module(backend.module)
        assert module.SCHEME == scheme_of(prefix), prefix
        assert callable(getattr(module, entry)), f"{backend.module} has no {entry}"


def imported_after(code: str) -> set[str]:
    """The drivers / calib / ur-rtde modules a fresh interpreter has imported after running code."""
    roots = ("drivers", "calib", "rtde_control", "rtde_receive", "serial")
    probe = f"import sys\n{code}\nprint(' '.join(m for m in sys.modules if m.split('.')[0] in {roots!r}))"
    out = subprocess.run([sys.executable, "-c", probe], cwd=REPO, capture_output=True, text=True, timeout=60,
                         check=True)
    return set(out.stdout.split())


def test_backends_are_imported_only_when_a_url_asks_for_them() -> None:
    """One interpreter per step: importing the registry loads no backend; a serial tracker loads no
    simulator; a UR robot loads no simulator and no fake; the simulator needs only the UR wire module."""
    bare = imported_after("import drivers.registry")
    backends = ("drivers.sim", "drivers.fake", "drivers.ur", "drivers.serial", "drivers.tpi", "calib", "rtde",
                "serial")
    shared = {"calib", "calib.errors", "calib.motion"}  # the error base and the motion-time model: no backend
    assert not {m for m in bare if m.startswith(backends)} - shared, bare
    serial = imported_after("from drivers.registry import open_tracker; open_tracker('serial:/dev/null')")
    assert "drivers.serial_tracker" in serial and not any(m.startswith("drivers.sim") for m in serial)
    ur = imported_after("from drivers.registry import open_robot; open_robot('ur://127.0.0.2')")
    assert "drivers.ur.robot" in ur and not any(m.startswith(("drivers.sim", "drivers.fake")) for m in ur)
    sim = imported_after("import drivers.sim.ur_controller")
    assert "drivers.ur.wire" in sim and not {"drivers.ur.robot", "drivers.ur.worker"} & sim
    assert not any(m.startswith("rtde") for m in sim)


def test_a_new_scheme_is_one_module_and_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "toy_backend.py").write_text(
        "from drivers.fake import FakeRobot\nfrom drivers.sim.cell import Cell, CellConfig\n"
        "from drivers.base import DriverError\nSCHEME = 'toy'\n"
        "def open_robot(url, **context):\n"
        "    if url != 'toy://arm':\n"
        "        raise DriverError(f\"unknown toy '{url}'\")\n"
        "    return FakeRobot(Cell(CellConfig.default()))\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(DriverError, match="unknown robot URL 'toy://arm': use one of fake, fake://, ur://HOST$"):
        open_robot("toy://arm")
    monkeypatch.setitem(ROBOTS, "toy://", Backend("toy_backend", "toy://NAME"))  # the one line
    robot = open_robot(" toy://arm ")
    assert isinstance(robot, FakeRobot) and isinstance(robot, Robot)
    with pytest.raises(DriverError, match="unknown toy 'toy://leg'"):  # the module refuses its own URLs
        open_robot("toy://leg")
    with pytest.raises(DriverError, match="use one of fake, fake://, ur://HOST, toy://NAME$"):
        open_robot("kuka://x")


@pytest.mark.parametrize("url, message", [
    ("ur", "unknown robot URL 'ur': use one of"),  # only the fakes' scheme alone is a URL
    ("fake:x", "unknown robot URL 'fake:x'"),
    ("ur://127.0.0.2:arrive_tol_rad=1", r"option arrive_tol_rad=1 in 'ur://127.0.0.2:arrive_tol_rad=1' is "
                                        r"outside \[1e-05, 0.01\]"),
    ("ur://127.0.0.2:frequency", "bad option 'frequency' in 'ur://127.0.0.2:frequency': use key=value"),
])
def test_robot_urls_refused_in_one_line(url: str, message: str) -> None:
    with pytest.raises(DriverError, match=message) as err:
        open_robot(url)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("url, message", [
    ("serial:/dev/ttyUSB0?baud=fast", r"option baud=fast in 'serial:/dev/ttyUSB0\?baud=fast' is not an "
                                      "integer"),
    ("serial:/dev/ttyUSB0?parity=E", r"unknown option 'parity' in .* \(known: baud, timeout_s, retries\)"),
    ("tpi://10.0.0.1?mode=2d", "use mode=3d or mode=6dof"),
    ("tpi://", "has no host"),
    ("fake-serial://?speed=1", r"unknown option 'speed' in 'fake-serial://\?speed=1' \(known: cell, state\)"),
    ("tpi", "unknown tracker URL 'tpi': use one of fake, fake://, serial:PORT_OR_URL, fake-serial, "
            r"tpi://HOST\[:PORT\]$"),
])
def test_tracker_urls_refused_in_one_line(url: str, message: str) -> None:
    with pytest.raises(DriverError, match=message) as err:
        open_tracker(url)
    assert "\n" not in str(err.value)


def test_pyserial_url_options_stay_on_the_port() -> None:
    tracker = open_tracker("serial:spy://127.0.0.1:7?file=x.log&baud=9600&retries=0")
    assert tracker.link.baudrate == 9600 and tracker.retries == 0 and tracker.link.url == "spy://127.0.0.1:7?file=x.log"
    assert tracker.url == "serial:spy://127.0.0.1:7?file=x.log&baud=9600&retries=0"
    assert registry.shared_cell() is registry.shared_cell()
