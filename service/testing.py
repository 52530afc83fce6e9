"""Helpers for the service's tests and benchmarks: a private Redis server, worker processes, polling.

Everything here starts *real* processes (``redis-server``, ``facefit worker``) so tests exercise
the same code paths as a deployment; nothing is mocked.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Callable

import redis


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def unique_name(prefix: str = "facefit-test") -> str:
    return f"{prefix}-{uuid.uuid4().hex[:10]}"


class RedisServer:
    """A throw-away ``redis-server`` on a free port, with an append-only file so a restart keeps its data."""

    def __init__(self, port: int | None = None, persist: bool = True):
        self.port = port or free_port()
        self.dir = Path(tempfile.mkdtemp(prefix="facefit-redis-"))
        self.persist = persist
        self.process: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def start(self, timeout: float = 10.0) -> "RedisServer":
        exe = shutil.which("redis-server")
        if exe is None:
            raise RuntimeError("redis-server is not installed (apt-get install redis-server)")
        args = [exe, "--port", str(self.port), "--bind", "127.0.0.1", "--save", "", "--dir", str(self.dir),
                "--appendonly", "yes" if self.persist else "no", "--appendfsync", "always"]
        self.process = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        client = redis.Redis(port=self.port, socket_connect_timeout=0.2)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                if client.ping():
                    return self
            except redis.exceptions.ConnectionError:
                time.sleep(0.05)
        raise RuntimeError(f"redis-server did not start on port {self.port}")

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.kill()
            self.process.wait(10)
        self.process = None

    def close(self) -> None:
        self.stop()
        shutil.rmtree(self.dir, ignore_errors=True)


class WorkerProcess:
    """``facefit worker`` in a subprocess with the given environment."""

    def __init__(self, env: dict[str, str], name: str, log_path: Path | None = None):
        self.env = {**os.environ, **env}
        self.name = name
        self.log_path = log_path or Path(tempfile.mkstemp(prefix=f"{name}-", suffix=".log")[1])
        self.process: subprocess.Popen | None = None

    def start(self) -> "WorkerProcess":
        self._log = open(self.log_path, "ab")
        cmd = [sys.executable, "-m", "facefit.cli", "worker", "--name", self.name, "--log-level", "INFO"]
        self.process = subprocess.Popen(cmd, env=self.env, stdout=self._log, stderr=subprocess.STDOUT,
                                        start_new_session=True)
        return self

    @property
    def pid(self) -> int:
        assert self.process is not None
        return self.process.pid

    def wait_registered(self, connection: redis.Redis, queue_name: str, timeout: float = 60.0) -> None:
        """Wait until the worker is listening on ``queue_name``."""
        from rq import Queue, Worker

        q = Queue(queue_name, connection=connection)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"worker {self.name} exited with {self.process.returncode}: {self.log()}")
            if any(w.name == self.name for w in Worker.all(queue=q)):
                return
            time.sleep(0.1)
        raise TimeoutError(f"worker {self.name} did not register in {timeout} s: {self.log()}")

    def kill(self, sig: int = signal.SIGKILL) -> None:
        """Signal the worker process only (its fit process dies with it: PR_SET_PDEATHSIG)."""
        if self.process is not None and self.process.poll() is None:
            os.kill(self.process.pid, sig)
            self.process.wait(20)

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            try:
                os.killpg(self.process.pid, signal.SIGKILL)  # the worker and any fit it runs
            except ProcessLookupError:
                pass
            self.process.wait(20)
        if getattr(self, "_log", None):
            self._log.close()

    def log(self, tail: int = 4000) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-tail:]
        except OSError:
            return ""


def wait_for(predicate: Callable[[], object], timeout: float, interval: float = 0.05, what: str = "condition"):
    """Poll ``predicate`` until it returns something truthy; return that, or raise TimeoutError."""
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        last = predicate()
        if last:
            return last
        time.sleep(interval)
    raise TimeoutError(f"timed out after {timeout} s waiting for {what} (last: {last!r})")


def delete_keys(connection: redis.Redis, *patterns: str) -> int:
    """Delete every key matching the patterns (test clean-up)."""
    n = 0
    for pattern in patterns:
        batch = list(connection.scan_iter(match=pattern, count=500))
        if batch:
            n += connection.delete(*batch)
    return n


def child_pids(pid: int) -> list[int]:
    """Pids whose parent is ``pid`` (Linux ``/proc``), e.g. the RQ work-horse of a worker."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        # the command name is in parentheses and may contain spaces: split after the last ')'
        fields = stat.rsplit(")", 1)[1].split()
        if int(fields[1]) == pid:
            out.append(int(entry.name))
    return out


def cleanup_queue(connection: redis.Redis, queue_name: str, key_prefix: str | None = None) -> int:
    """Remove every trace of a test queue from a shared Redis: its jobs (whatever their state),
    RQ's registries and results for them, and facefit's keys under ``key_prefix``."""
    n = 0
    for key in connection.scan_iter(match="rq:job:*", count=1000):
        if key.count(b":") != 2:
            continue
        if connection.hget(key, "origin") == queue_name.encode():
            job_id = key.decode().rsplit(":", 1)[1]
            n += delete_keys(connection, f"rq:job:{job_id}*", f"rq:results:{job_id}*",
                             f"rq:executions:{job_id}*", f"rq:execution:{job_id}*")
    n += delete_keys(connection, f"*:{queue_name}", f"*:{queue_name}:*")
    if key_prefix:
        n += delete_keys(connection, f"{key_prefix}:*")
    connection.srem("rq:queues", f"rq:queue:{queue_name}")
    return n


def start_api(env: dict[str, str], port: int, log: Path) -> subprocess.Popen:
    """``facefit serve`` on ``port`` with ``env``; returns once it answers ``/readyz``."""
    import urllib.request

    proc = subprocess.Popen([sys.executable, "-m", "facefit.cli", "serve", "--port", str(port), "--log-level",
                             "warning"], env={**os.environ, **env}, stdout=open(log, "wb"), stderr=subprocess.STDOUT)

    def up():
        if proc.poll() is not None:
            raise RuntimeError(f"facefit serve exited with {proc.returncode}: {log.read_text(errors='replace')[-2000:]}")
        try:
            return urllib.request.urlopen(f"http://127.0.0.1:{port}/readyz", timeout=1).status == 200
        except OSError:
            return False

    wait_for(up, 60, 0.2, "the API to answer /readyz")
    return proc


class ServiceStack:
    """A whole deployment on this machine: a private ``redis-server``, ``facefit serve`` on a free port and
    ``workers`` ``facefit worker`` processes, all with the settings in ``env`` (for browser tests and the
    page screenshot). Use as a context manager; ``url`` is the API's base URL."""

    def __init__(self, model_dir: Path, workers: int = 1, env: dict[str, str] | None = None):
        self.model_dir = Path(model_dir)
        self.n_workers = workers
        self.extra_env = dict(env or {})
        self.work = Path(tempfile.mkdtemp(prefix="facefit-stack-"))
        self.redis = RedisServer(persist=False)
        self.workers: list[WorkerProcess] = []
        self.api: subprocess.Popen | None = None
        self.port = free_port()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def __enter__(self) -> "ServiceStack":
        try:
            self.redis.start()
            name = unique_name("stack")
            self.env = {"FACEFIT_REDIS_URL": self.redis.url, "FACEFIT_MODEL_DIR": str(self.model_dir),
                        "FACEFIT_QUEUE_NAME": name, "FACEFIT_KEY_PREFIX": name, "FACEFIT_PROGRESS_INTERVAL": "0.2",
                        "FACEFIT_WORKERS": "1", **self.extra_env}
            conn = redis.Redis.from_url(self.redis.url)
            for i in range(self.n_workers):
                w = WorkerProcess(self.env, unique_name(f"sw{i}"), self.work / f"worker{i}.log").start()
                self.workers.append(w)
            self.api = start_api(self.env, self.port, self.work / "api.log")
            for w in self.workers:
                w.wait_registered(conn, name, 120)
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def logs(self) -> str:
        parts = [f"--- {p.name}\n{p.read_text(errors='replace')[-3000:]}" for p in sorted(self.work.glob("*.log"))]
        return "\n".join(parts)

    def close(self) -> None:
        for w in self.workers:
            w.stop()
        if self.api is not None and self.api.poll() is None:
            self.api.terminate()
            self.api.wait(10)
        self.redis.close()
        shutil.rmtree(self.work, ignore_errors=True)


def chromium_driver(width: int = 1280, height: int = 900, offline: bool = False):
    """A headless Debian ``chromium`` driven through ``chromedriver`` (Selenium), with the browser
    console captured (``driver.get_log("browser")``) and WebGL on SwiftShader (no GPU needed).
    ``offline``: the browser resolves no host but 127.0.0.1, as on a machine without internet.

    Raises ``RuntimeError`` saying what to install when either program is missing."""
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    driver_exe = shutil.which("chromedriver")
    if browser is None or driver_exe is None:
        raise RuntimeError("the browser tests need Debian's chromium and chromium-driver "
                           "(apt-get install -y chromium chromium-driver; .ci/run installs them)")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = browser
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", f"--window-size={width},{height}",
                "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--hide-scrollbars",
                "--force-device-scale-factor=1"):
        options.add_argument(arg)
    if offline:
        options.add_argument("--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1")
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    return webdriver.Chrome(service=Service(driver_exe), options=options)
