"""The benchmark's headless Chromium (services/bench/browser.py) runs below the cell's priority:
every process it started is at BROWSER_NICENESS, and so is its session's autogroup; a process
started beside it, and this process's own autogroup, are not. Capped, every process of it is in
the CPU quota, which holds a spinning process to its share of a core and is removed after."""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

import pytest

from services.bench.browser import (BROWSER_NICENESS, CpuQuota, HeadlessBrowser, autogroup_niceness, browser_missing,
                                    descendants)
from services.bench.common import process_cpu_s

pytestmark = [pytest.mark.integration,
              pytest.mark.skipif(bool(browser_missing()), reason=f"needs {browser_missing()} (make setup installs them)")]


def comm(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        return ""


def test_the_browser_and_its_page_run_niced_and_the_cell_does_not():
    service = subprocess.Popen(["sleep", "60"])  # a cell service, started before the browser
    try:
        with HeadlessBrowser() as browser:
            browser.show("data:text/html,<p>console ready</p>", "console ready")
            chromium = [pid for pid in descendants(os.getpid()) if comm(pid) == "chromium"]
            assert len(chromium) >= 2, [(pid, comm(pid)) for pid in descendants(os.getpid())]  # browser + renderer
            assert {os.getpriority(os.PRIO_PROCESS, pid) for pid in chromium} == {BROWSER_NICENESS}
            assert os.getpriority(os.PRIO_PROCESS, service.pid) == os.getpriority(os.PRIO_PROCESS, os.getpid())
            own_group = autogroup_niceness(os.getpid())
            if own_group is not None:  # autogroup scheduling (Linux's default on desktops and here)
                assert {autogroup_niceness(pid) for pid in chromium} == {BROWSER_NICENESS}
                assert autogroup_niceness(service.pid) == own_group < BROWSER_NICENESS
    finally:
        service.kill()
        service.wait()


def cgroup_of(pid: int) -> str:
    """The CPU controller's cgroup of ``pid`` (v1 "cpu" line, else the v2 one)."""
    lines = Path(f"/proc/{pid}/cgroup").read_text().splitlines()
    picked = [line for line in lines if "cpu" in line.split(":")[1].split(",")] or [line for line in lines if line.startswith("0::")]
    return picked[0].split(":", 2)[2]


def test_a_cpu_quota_caps_its_processes_and_is_gone_after():
    with CpuQuota(0.2, name=f"swerve-test-{os.getpid()}") as quota:
        if quota.path is None:
            pytest.skip("no CPU cgroup can be made here (not root, or no CPU controller)")
        spinner = subprocess.Popen(["python3", "-c", "while True: pass"])
        try:
            assert quota.add([spinner.pid]) == 1
            assert cgroup_of(spinner.pid).endswith(quota.path.name)
            cpu0, t0 = process_cpu_s(spinner.pid), time.monotonic()
            time.sleep(2.0)
            share = (process_cpu_s(spinner.pid) - cpu0) / (time.monotonic() - t0)
            assert 0.0 < share <= 0.2 * 1.3, share  # a spinning loop would take a whole core
        finally:
            spinner.kill()
            spinner.wait()
        path = quota.path
    assert not path.exists()


def test_the_capped_browser_and_its_page_run_in_the_quota_and_the_cell_does_not():
    service = subprocess.Popen(["sleep", "60"])
    try:
        with CpuQuota(0.5, name=f"swerve-test-{os.getpid()}") as quota:
            if quota.path is None:
                pytest.skip("no CPU cgroup can be made here (not root, or no CPU controller)")
            with HeadlessBrowser(quota) as browser:
                browser.show("data:text/html,<p>console ready</p>", "console ready")
                chromium = [pid for pid in descendants(os.getpid()) if comm(pid) == "chromium"]
                assert len(chromium) >= 2
                assert {cgroup_of(pid).rsplit("/", 1)[-1] for pid in chromium} == {quota.path.name}
                assert cgroup_of(service.pid) == cgroup_of(os.getpid()) != cgroup_of(chromium[0])
                # A page spinning in a worker takes what the cap gives, counted once per process.
                browser._page.evaluate("window.spin = new Worker(URL.createObjectURL(new Blob(['while (true) {}'])))")
                time.sleep(0.5)
                cpu0, t0 = browser.cpu_s(), time.monotonic()
                time.sleep(2.0)
                share = (browser.cpu_s() - cpu0) / (time.monotonic() - t0)
                assert 0.05 < share <= 0.5 * 1.3, share
    finally:
        service.kill()
        service.wait()
