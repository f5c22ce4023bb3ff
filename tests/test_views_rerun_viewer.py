"""Recordings opened in the real Rerun viewer: the native viewer of the rerun-sdk wheel, run
headless on Mesa's software Vulkan driver (lavapipe) and driven through ``rerun.Viewer``.

Each view is screenshotted on its own and checked by its pixels: a plot has coloured (line)
pixels across the whole width of its plot area (with the cursor at the start of the timeline,
so a plot that showed only a window around the cursor would fail), a text view has text.
Skipped when the software renderer is missing (``apt-get install -y mesa-vulkan-drivers``).

With HESS_UPDATE_SCREENSHOTS=1 the whole-viewer screenshots go to docs/img/ (look at them).
"""

from __future__ import annotations

import glob
import io
import os
import socket
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

import hessdsl
from hessdsl.views import rerun_log

SHORT = Path(__file__).parent / "data" / "short_study.hess"
DOCS_IMG = Path(__file__).parent.parent / "docs" / "img"
SIZE = (1600, 1000)
ICD = sorted(glob.glob("/usr/share/vulkan/icd.d/lvp_icd.*.json"))

pytestmark = pytest.mark.skipif(
    not ICD, reason="no software Vulkan driver for the headless Rerun viewer "
                    "(apt-get install -y mesa-vulkan-drivers)")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def viewer(tmp_path_factory):
    """A headless native viewer of its own (private HOME: no settings carry over)."""
    import rerun_cli
    from rerun import Viewer

    home = tmp_path_factory.mktemp("viewer_home")
    env = {**os.environ, "VK_ICD_FILENAMES": ICD[0], "HOME": str(home),
           "XDG_CONFIG_HOME": str(home / "config"), "XDG_DATA_HOME": str(home / "data"),
           "XDG_CACHE_HOME": str(home / "cache")}
    port = _free_port()
    # the binary itself, not the pip wrapper script (which would outlive a terminate)
    exe = Path(rerun_cli.__file__).with_name("rerun")
    log = open(home / "viewer.log", "w+b")
    proc = subprocess.Popen([str(exe), "--headless", "--bind", "127.0.0.1", "--port", str(port),
                             "--window-size", f"{SIZE[0]}x{SIZE[1]}", "--hide-welcome-screen"],
                            stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            env=env)
    try:
        deadline = time.monotonic() + 20
        while True:
            if proc.poll() is not None:
                log.seek(0)
                pytest.fail(f"the viewer exited ({proc.returncode}): {log.read()[-2000:]!r}")
            try:
                v = Viewer.connect(f"rerun+http://127.0.0.1:{port}/proxy")
                v.get_state()
                break
            except Exception:  # noqa: BLE001 - not listening yet
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        yield v
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()


@pytest.fixture(scope="module")
def results():
    return hessdsl.load(SHORT).run(keep_traces=True)


def show(v, path: Path, timeline: str, tab: int | str = 0):
    """Open ``path``, select ``tab`` of the root tabs (its index or name) and put the cursor
    at the start of ``timeline``. Returns the whole-viewer screenshot once it has settled, and
    the views of the tab by name."""
    if v.get_state().recordings:
        v.close("all")
    opened = v.open(str(path)).store_ids
    deadline = time.monotonic() + 20
    while True:
        st = v.get_state()
        rec = next((r for r in st.recordings if r.store_id == st.active_recording), None)
        if not st.loading and rec is not None and rec.store_id in opened and rec.timelines:
            break
        assert time.monotonic() < deadline, f"{path} still loading"
        time.sleep(0.1)
    bp = v.get_blueprint().blueprint
    (tabs,) = [k for k, val in bp.items()
               if val.get("ContainerBlueprint", {}).get("container_kind") == "Tabs"]
    contents = bp[tabs]["ContainerBlueprint"]["contents"]
    if isinstance(tab, str):
        names = [bp[f"/{c}"]["ContainerBlueprint"].get("display_name") for c in contents]
        tab = names.index(tab)
    v.set_blueprint({tabs: {"ContainerBlueprint": {"active_tab": contents[tab]}}},
                    of="recording", mode="partial")
    shown = views_under(bp, contents[tab])
    line = next(t for t in rec.timelines if t.name == timeline)
    if line.time_type == "sequence":
        v.set_time(timeline, sequence=line.start, play_state="paused")
    else:
        v.set_time(timeline, duration=line.start / 1e9, play_state="paused")
    png = settle(v)
    return png, {view.name: view for view in v.get_state().views if str(view.view_id) in shown}


def settle(v, timeout: float = 15.0) -> bytes:
    """The whole-viewer screenshot once two of them 0.5 s apart are identical (chunks load
    after the open)."""
    deadline = time.monotonic() + timeout
    prev = None
    while True:
        time.sleep(0.5)
        png = v.take_screenshot()
        if png == prev or time.monotonic() > deadline:
            return png
        prev = png


def pixels(png: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)


def coloured(img: np.ndarray) -> np.ndarray:
    """Pixels of a series (saturated colour; background, grid, axes and text are grey)."""
    return (img.max(axis=2) - img.min(axis=2)) > 60


def plot_coverage(img: np.ndarray) -> float:
    """Share of the plot's columns that have line pixels, right of the y labels and the
    legend's colour dots (top left); labels, grid and cursor are grey."""
    return float(coloured(img)[:, 80:-4].any(axis=0).mean())


def text_pixels(img: np.ndarray) -> int:
    """Bright pixels (text on the dark theme), below the view's title bar."""
    return int((img[30:].min(axis=2) > 150).sum())


def views_under(bp: dict, item: str) -> set[str]:
    """The ids of the views in a blueprint container (``container/<id>``), at any depth."""
    if item.startswith("view/"):
        return {item.removeprefix("view/")}
    contents = bp[f"/{item}"]["ContainerBlueprint"].get("contents", [])
    return set().union(*(views_under(bp, c) for c in
                         ([contents] if isinstance(contents, str) else contents)))


def check_views(v, views: dict, expect_plots: set[str], expect_texts: set[str],
                min_cover: float = 0.9):
    assert expect_plots | expect_texts <= set(views), sorted(views)
    for name in expect_plots:
        cover = plot_coverage(pixels(v.take_screenshot(views[name].view_id)))
        assert cover >= min_cover, f"{name!r}: lines over {cover:.0%} of the plot width"
    for name in expect_texts:
        img = pixels(v.take_screenshot(views[name].view_id))
        assert text_pixels(img) > 500, f"{name!r} shows no text"


def keep(name: str, png: bytes, tmp_path: Path) -> None:
    (tmp_path / name).write_bytes(png)
    if os.environ.get("HESS_UPDATE_SCREENSHOTS") == "1":
        (DOCS_IMG / name).write_bytes(png)


@pytest.fixture(scope="module")
def sweep_rrd(results, tmp_path_factory):
    path = tmp_path_factory.mktemp("rrd") / "sweep.rrd"
    rerun_log.write_recording(results, path)
    return path


def test_default_blueprint_shows_the_optimum_over_the_whole_cycle(viewer, results, sweep_rrd,
                                                                  tmp_path):
    png, views = show(viewer, sweep_rrd, "time")
    keep("rerun_cycle.png", png, tmp_path)
    assert pixels(png).shape[:2] == (SIZE[1], SIZE[0])
    check_views(viewer, views, {"power [W]", "state of charge", "temperature [K]",
                                "speed [m/s]", "current [A]", "voltage [V]"}, {"design"})
    best = rerun_log.best_point(results)
    assert all(view.origin.startswith(rerun_log.design_entity(best)) for view in views.values())


def test_gamma_timeline_shows_the_sweep_summary(viewer, results, sweep_rrd, tmp_path):
    png, views = show(viewer, sweep_rrd, rerun_log.GAMMA_TIMELINE, tab=1)
    keep("rerun_sweep.png", png, tmp_path)
    # the feasible γ (0.25..1) of the grid 0..1: the lines cover the γ they have
    check_views(viewer, views, {"J_E [kWh] vs γ [‰]", "J_TCO [USD] vs γ [‰]",
                                *[f"ΔSoC {s} vs γ [‰]" for s in results.stores()]}, {"study"},
                min_cover=0.7)
    bars = pixels(viewer.take_screenshot(
        views["J_E − best J_E [Wh] vs γ (colours as J_E)"].view_id))
    assert coloured(bars).sum() > 1000, "the bar chart is empty"


def test_an_infeasible_design_says_why_above_its_traces(viewer, results, sweep_rrd, tmp_path):
    """Another design's tab: the same views on its entities, the reason above its traces."""
    bad = next(p for p in results.points if not p.feasible)
    png, views = show(viewer, sweep_rrd, "time", tab=f"{bad.pair[1]}, γ = {bad.gamma:g}")
    keep("rerun_infeasible.png", png, tmp_path)
    check_views(viewer, views, {"power [W]", "speed [m/s]", "state of charge"},
                {"why it is infeasible", "design"})
    assert all(view.origin.startswith(rerun_log.design_entity(bad)) for view in views.values())
