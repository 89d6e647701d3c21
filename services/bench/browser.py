"""A headless Chromium showing a page: Debian's ``chromium`` driven by Playwright (no
``playwright install``), for the benchmark that measures the cell with the console open.

An operator's browser runs on the operator's machine. On the benchmark's host it shares the
cell's cores, and without a GPU Chromium draws the 3D view in software: on 2 cores that alone
pushed the load to 9 and stalled the cell's services. The benchmark's Chromium therefore runs
at ``BROWSER_NICENESS``, so that it takes the cores the cell leaves idle, as a browser
elsewhere would; the console itself (the cell's process serving it) keeps its priority.
Chromium leads a session of its own, and with Linux's autogroup scheduling a niceness counts
only within its session's group: its group gets the niceness too (as the simulator's render
process does, sim/camera.py), never this process's own group.

A niceness does not keep a software renderer off the cell's cores when they are hyperthreads
of one host core (BENCHMARKS.md, monitor: the stop came 16 ms later with a page open). With
``cpu_share`` the browser's processes also go into a CPU cgroup of their own, capped at that
share of one core (:class:`CpuQuota`): a browser on a slow laptop elsewhere, which the console
must serve without the cell noticing, while the console itself runs unconfined in the cell.
"""

from __future__ import annotations

import os
import re
import shutil
import time
from pathlib import Path

from services.common import priority

from . import missing_modules
from .common import process_cpu_s

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
#: The page is drawn in software (no GPU): the first load may take long on a loaded machine.
PAGE_READY_S = 90.0
#: Niceness of the browser's processes (module docstring).
BROWSER_NICENESS = 19


def parent(pid: int) -> int | None:
    """The parent process id of ``pid`` (None when it has ended)."""
    try:
        # "pid (comm) state ppid ...": comm may hold spaces and parentheses
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, IndexError, ValueError):
        return None


def descendants(pid: int) -> list[int]:
    """The process ids below ``pid`` (Linux /proc; processes that end meanwhile are skipped)."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        if (ppid := parent(int(stat.parent.name))) is not None:
            children.setdefault(ppid, []).append(int(stat.parent.name))
    found, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.append(child)
            todo.append(child)
    return found


def lower_priority(pids: list[int], niceness: int) -> int:
    """Set each process's niceness, and that of its autogroup when it leads another session
    than this process's, to at least ``niceness``; how many processes were set."""
    done, own_session = 0, os.getsid(0)
    for pid in pids:
        try:
            if not priority.lower_priority(pid, niceness):
                continue
            if os.getsid(pid) != own_session:
                _lower_autogroup(pid, niceness)
            done += 1
        except OSError:  # ended meanwhile
            continue
    return done


def autogroup_niceness(pid: int) -> int | None:
    """The niceness of ``pid``'s autogroup ("/autogroup-N nice K"), None without autogroups."""
    try:
        return int(Path(f"/proc/{pid}/autogroup").read_text().split()[-1])
    except (OSError, ValueError, IndexError):
        return None


def _lower_autogroup(pid: int, niceness: int) -> None:
    current = autogroup_niceness(pid)
    if current is not None and current < niceness:
        Path(f"/proc/{pid}/autogroup").write_text(str(niceness))


class CpuQuota:
    """A CPU cgroup capping its processes at ``share`` of one core (cgroup v2 ``cpu.max``, or
    v1's ``cpu.cfs_quota_us``); :attr:`path` is None where this process may not make one (no
    CPU controller, not root). Processes forked inside it stay inside. Use as a context
    manager: leaving moves the processes still inside back to the root and removes it."""

    PERIOD_US = 100_000

    def __init__(self, share: float, name: str = f"swerve-bench-{os.getpid()}"):
        self.share = float(share)
        self.path = self._make(name)

    def _make(self, name: str) -> Path | None:
        quota_us = max(1000, round(self.share * self.PERIOD_US))
        v2 = Path("/sys/fs/cgroup")
        try:
            if "cpu" in (v2 / "cgroup.controllers").read_text().split():
                (v2 / "cgroup.subtree_control").write_text("+cpu")
                path = v2 / name
                path.mkdir(exist_ok=True)
                (path / "cpu.max").write_text(f"{quota_us} {self.PERIOD_US}")
                return path
        except OSError:
            pass
        v1 = Path("/sys/fs/cgroup/cpu")
        try:
            path = v1 / name
            path.mkdir(exist_ok=True)
            (path / "cpu.cfs_period_us").write_text(str(self.PERIOD_US))
            (path / "cpu.cfs_quota_us").write_text(str(quota_us))
            return path
        except OSError:
            return None

    def add(self, pids: list[int]) -> int:
        """Move ``pids`` (whole processes) into the cgroup; how many went in."""
        done = 0
        for pid in pids if self.path is not None else ():
            try:
                (self.path / "cgroup.procs").write_text(str(pid))
                done += 1
            except OSError:  # ended meanwhile
                continue
        return done

    def __enter__(self) -> "CpuQuota":
        return self

    def __exit__(self, *exc) -> None:
        if self.path is None:
            return
        for pid in (self.path / "cgroup.procs").read_text().split():
            try:
                (self.path.parent / "cgroup.procs").write_text(pid)
            except OSError:
                continue
        try:
            self.path.rmdir()
        except OSError:
            pass


def browser_missing() -> list[str]:
    """What a browser run lacks: the ``playwright`` module and/or the ``chromium`` program."""
    return missing_modules("playwright") + ([] if shutil.which(CHROMIUM) else ["chromium (apt-get install chromium)"])


class HeadlessBrowser:
    """One Chromium; :meth:`show` opens a page (its WebSocket to the console stays open, so the
    console draws for it) and :meth:`hide` closes it (no client: the console has no one to draw
    for). Use as a context manager.

    ``quota``: a :class:`CpuQuota` every process of the browser goes into (module docstring).
    """

    def __init__(self, quota: CpuQuota | None = None) -> None:
        from playwright.sync_api import sync_playwright

        before = set(descendants(os.getpid()))  # the cell's services, among others
        self._playwright = sync_playwright().start()
        try:
            self._browser = self._playwright.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        except BaseException:
            self._playwright.stop()
            raise
        self._page = None
        self._quota = quota
        # Playwright's driver and the Chromium it launched: what is new below this process.
        started = set(descendants(os.getpid())) - before
        self._top = sorted(pid for pid in started if parent(pid) not in started)  # the rest is below these
        self._lower_priority()

    @property
    def pids(self) -> list[int]:
        """Playwright's driver, Chromium and its processes, as they are now."""
        return sorted({pid for top in self._top for pid in [top, *descendants(top)]})

    def cpu_s(self) -> float:
        """CPU seconds the browser's processes have used (ended renderers no longer count)."""
        return sum(process_cpu_s(top) for top in self._top)  # each with the processes below it

    def _lower_priority(self) -> None:
        pids = self.pids
        lower_priority(pids, BROWSER_NICENESS)
        if self._quota is not None:
            self._quota.add(pids)

    def __enter__(self) -> "HeadlessBrowser":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def show(self, url: str, ready_pattern: str) -> None:
        """Open ``url`` and wait until its text matches ``ready_pattern`` (a regex, multi-line).

        Raises
        ------
        TimeoutError
            The pattern did not appear within PAGE_READY_S.
        """
        self.hide()
        self._page = self._browser.new_page(viewport={"width": 1400, "height": 900})
        self._lower_priority()  # the page's renderer is a new process
        self._page.goto(url)
        deadline = time.monotonic() + PAGE_READY_S
        while not re.search(ready_pattern, self._page.inner_text("body"), re.M):
            if time.monotonic() > deadline:
                raise TimeoutError(f"{url} did not show {ready_pattern!r} within {PAGE_READY_S:g} s")
            time.sleep(0.1)

    def hide(self) -> None:
        if self._page is not None:
            self._page.close()
            self._page = None

    def close(self) -> None:
        try:
            self.hide()
            self._browser.close()
        finally:
            self._playwright.stop()
