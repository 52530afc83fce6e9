"""Load benchmark of the service (not a test): ``python -m service.bench``.

1. **API latency.** Starts a private ``redis-server`` and ``facefit serve`` (uvicorn, real HTTP on
   loopback) and drives ``GET /v1/fits/{id}`` and ``POST /v1/fits`` (a 512×512 dev photo with its
   68 landmarks, so each POST sniffs, decodes and validates the image) with ``wrk`` and 50
   concurrent connections. Plain wrk is closed-loop (each connection sends its next request as
   soon as the answer arrives), so it measures the saturated server. The open-loop runs
   (``--rates``) use a small raw-socket asyncio client: 50 keep-alive connections sending on
   independent random schedules at ``rate`` requests per second in total, latency counted on the
   client from each request's scheduled time. Each open-loop run sends ``--requests`` (3000)
   requests after ``--warmup`` seconds of the same load, and reports p50/p90/p95/p99 with a 95 %
   confidence interval of the p99, the API process's own CPU time per request (from ``/proc``,
   which hardly depends on what else loads the machine), how long per request the API waited for
   a CPU (runnable but not running: ``/proc/<pid>/task/*/schedstat``) and the machine's load
   average before and after. ``--api-keys`` runs the same with API keys on (every request authenticated, per-key
   limit raised); ``--ab N`` instead runs only ``POST`` at 50 req/s with keys off and on, N times.
2. **Worker scaling.** Submits the same N fits to 1, then 2, ``facefit worker`` processes and
   reports jobs per minute from the jobs' own start/end times.

Prints markdown tables and writes JSON to ``bench/results/service.json``. This module does not
import the engine; the API and worker processes do.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import redis

from .testing import RedisServer, WorkerProcess, child_pids, free_port, start_api, unique_name, wait_for

ROOT = Path(__file__).resolve().parent.parent
LUA = ROOT / "bench" / "load" / "post.lua"


def _shared() -> Path:
    return Path(os.environ.get("FACEFIT_SHARED", ROOT.parent / "shared"))


def multipart_body(image: bytes, pts: bytes, fields: dict[str, str]) -> tuple[bytes, str]:
    boundary = uuid.uuid4().hex
    parts = []
    for name, value in fields.items():
        parts.append(f"--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"\r\n\r\n{value}\r\n".encode())
    for name, filename, data, ctype in (("image", "face.jpg", image, "image/jpeg"),
                                        ("landmarks", "face.pts", pts, "text/plain")):
        parts.append(f"--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"; filename=\"{filename}\"\r\n"
                     f"Content-Type: {ctype}\r\n\r\n".encode() + data + b"\r\n")
    parts.append(f"--{boundary}--\r\n".encode())
    return b"".join(parts), boundary


_UNIT = {"us": 1e-3, "ms": 1.0, "s": 1e3}


def _ms(text: str) -> float:
    m = re.match(r"([\d.]+)(us|ms|s)", text)
    return float(m.group(1)) * _UNIT[m.group(2)]


def run_wrk(url: str, clients: int, seconds: int, script: Path | None = None, env: dict | None = None,
            headers: dict[str, str] | None = None) -> dict:
    cmd = ["wrk", "-t", str(min(2, clients)), "-c", str(clients), "-d", f"{seconds}s", "--latency", "--timeout", "10s"]
    for name, value in (headers or {}).items():
        cmd += ["-H", f"{name}: {value}"]
    if script:
        cmd += ["-s", str(script)]
    out = subprocess.run(cmd + [url], capture_output=True, text=True, env={**os.environ, **(env or {})}).stdout
    lat = dict(re.findall(r"^\s+(50|75|90|99)%\s+(\S+)", out, re.M))
    rps = re.search(r"Requests/sec:\s+([\d.]+)", out)
    total = re.search(r"(\d+) requests in", out)
    non2xx = re.search(r"Non-2xx or 3xx responses: (\d+)", out)
    sock = re.search(r"Socket errors: connect (\d+), read (\d+), write (\d+), timeout (\d+)", out)
    return {"clients": clients, "seconds": seconds, "requests": int(total.group(1)) if total else 0,
            "rps": float(rps.group(1)) if rps else 0.0,
            "p50_ms": _ms(lat["50"]) if "50" in lat else None, "p90_ms": _ms(lat["90"]) if "90" in lat else None,
            "p99_ms": _ms(lat["99"]) if "99" in lat else None,
            "errors": (int(non2xx.group(1)) if non2xx else 0) + (sum(map(int, sock.groups())) if sock else 0),
            "raw": out}


async def _paced(host: str, port: int, request: bytes, clients: int, rate: float, seconds: float,
                 seed: int = 0) -> dict:
    """Open loop: ``clients`` keep-alive connections, each sending on its own schedule (uniform
    random phase, exponential gaps) so that together they send ``rate`` requests per second.

    A raw asyncio HTTP/1.1 client (pre-built request bytes, Content-Length framing), so the load
    generator itself costs little CPU on a machine it shares with the server. Latency is measured
    from the request's *scheduled* time, so a late answer also delays the next request's count
    (no coordinated omission).
    """
    import random

    rng = random.Random(seed)
    mean_gap = clients / rate
    latencies: list[float] = []
    errors = 0
    kinds: dict[str, int] = {}

    async def read_response(reader) -> int:
        head = await reader.readuntil(b"\r\n\r\n")
        status = int(head.split(b" ", 2)[1])
        length = 0
        for line in head.split(b"\r\n"):
            if line.lower().startswith(b"content-length:"):
                length = int(line.split(b":", 1)[1])
        if length:
            await reader.readexactly(length)
        return status

    reconnects = 0

    async def client(i: int):
        nonlocal errors, reconnects
        reader, writer = await asyncio.open_connection(host, port)
        local = random.Random(rng.random())
        t_start = time.perf_counter()
        due = t_start + local.uniform(0, mean_gap)
        try:
            while due < t_start + seconds:
                await asyncio.sleep(max(0.0, due - time.perf_counter()))
                try:
                    writer.write(request)
                    await writer.drain()
                    status = await read_response(reader)
                except (ConnectionResetError, asyncio.IncompleteReadError):
                    # the server closed an idle keep-alive connection (uvicorn: after 5 s), as a
                    # browser would see it: reconnect and send again, the wait counts as latency
                    reconnects += 1
                    writer.close()
                    reader, writer = await asyncio.open_connection(host, port)
                    writer.write(request)
                    await writer.drain()
                    status = await read_response(reader)
                latencies.append((time.perf_counter() - due) * 1e3)
                if status >= 300:
                    errors += 1
                    kinds[str(status)] = kinds.get(str(status), 0) + 1
                due += local.expovariate(1.0 / mean_gap)
        except (OSError, asyncio.IncompleteReadError) as exc:
            errors += 1
            kinds[type(exc).__name__] = kinds.get(type(exc).__name__, 0) + 1
        finally:
            writer.close()

    t0 = time.perf_counter()
    await asyncio.gather(*(client(i) for i in range(clients)))
    elapsed = time.perf_counter() - t0
    return {"clients": clients, "target_rps": rate, "rps": len(latencies) / elapsed, **quantiles(latencies),
            "errors": errors, "error_kinds": kinds, "reconnects": reconnects}


def quantiles(latencies: list[float]) -> dict:
    """p50/p90/p95/p99/max of ``latencies`` (ms), and a 95 % confidence interval of the p99 from the
    order statistics (binomial ranks), which says whether a run had enough requests to tell."""
    xs = sorted(latencies)
    n = len(xs)
    if not n:
        return {"requests": 0, "p50_ms": None, "p90_ms": None, "p95_ms": None, "p99_ms": None, "max_ms": None}
    rank = lambda r: xs[min(n - 1, max(0, int(r)))]
    half = 1.96 * math.sqrt(n * 0.99 * 0.01)
    return {"requests": n, "p50_ms": rank(0.50 * n), "p90_ms": rank(0.90 * n), "p95_ms": rank(0.95 * n),
            "p99_ms": rank(0.99 * n), "p99_ci_ms": [rank(0.99 * n - half), rank(0.99 * n + half + 1)],
            "max_ms": xs[-1]}


def _http_request(method: str, path: str, port: int, body: bytes = b"", content_type: str | None = None,
                  headers: dict[str, str] | None = None) -> bytes:
    head = [f"{method} {path} HTTP/1.1", f"Host: 127.0.0.1:{port}", "Connection: keep-alive"]
    head += [f"{k}: {v}" for k, v in (headers or {}).items()]
    if body:
        head += [f"Content-Type: {content_type}", f"Content-Length: {len(body)}"]
    return ("\r\n".join(head) + "\r\n\r\n").encode() + body


def _cpu_seconds(pid: int) -> float:
    """CPU time (user + system) of ``pid`` and its children (uvicorn's worker processes), from /proc."""
    total = 0
    for p in (pid, *child_pids(pid)):
        try:
            fields = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += int(fields[11]) + int(fields[12])  # utime, stime
    return total / os.sysconf("SC_CLK_TCK")


def _run_queue_seconds(pid: int) -> float:
    """Time the threads of ``pid`` and its children spent runnable but waiting for a CPU (schedstat)."""
    total = 0
    for p in (pid, *child_pids(pid)):
        for task in Path(f"/proc/{p}/task").glob("*"):
            try:
                total += int((task / "schedstat").read_text().split()[1])
            except (OSError, IndexError, ValueError):
                continue
    return total / 1e9


def _measured(pid: int, label: str, run) -> dict:
    # the API's own CPU per request hardly depends on other load, unlike the latencies; the machine's
    # 1-minute load average and the API's wait for a CPU say how much the other load delayed it
    load0, c0, w0 = os.getloadavg()[0], _cpu_seconds(pid), _run_queue_seconds(pid)
    r = run()
    n = max(r["requests"], 1)
    return {"label": label, **r, "api_cpu_ms": (_cpu_seconds(pid) - c0) * 1e3 / n,
            "api_cpu_wait_ms": (_run_queue_seconds(pid) - w0) * 1e3 / n, "load": [load0, os.getloadavg()[0]]}


def jobs_per_minute(conn, queue_name: str, job_ids: list[str]) -> tuple[float, float]:
    from rq.job import Job

    jobs = [Job.fetch(j, connection=conn) for j in job_ids]
    start = min(j.started_at for j in jobs)
    end = max(j.ended_at for j in jobs)
    span = (end - start).total_seconds()
    return len(jobs) / span * 60.0, span


def _print_runs(runs: list[dict]) -> None:
    print("| run | requests | req/s | p50 ms | p90 ms | p95 ms | p99 ms (95 % CI) | max ms | errors (reconnects) "
          "| API CPU ms / request | API wait for a CPU ms / request | load average before → after |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in runs:
        ci = r.get("p99_ci_ms")
        ci = f" ({ci[0]:.1f}–{ci[1]:.1f})" if ci else ""
        p95 = f"{r['p95_ms']:.1f}" if r.get("p95_ms") is not None else "–"
        reconnects = f" ({r['reconnects']})" if "reconnects" in r else ""
        load = r.get("load")
        load = f"{load[0]:.1f} → {load[1]:.1f}" if load else "–"
        print(f"| {r['label']} | {r['requests']} | {r['rps']:.0f} | {r['p50_ms']:.1f} | {r['p90_ms']:.1f} | {p95} | "
              f"**{r['p99_ms']:.1f}**{ci} | {r.get('max_ms') or float('nan'):.1f} | {r['errors']}{reconnects} | "
              f"{r.get('api_cpu_ms', float('nan')):.2f} | {r.get('api_cpu_wait_ms', float('nan')):.2f} | {load} |")


def _print_report(args, results: dict) -> None:
    if not args.skip_latency and not args.ab:
        print(f"\n## API latency, {args.clients} concurrent clients, loopback, uvicorn workers: {args.uvicorn_workers}, "
              f"API keys {'on' if args.api_keys else 'off'} "
              f"(load average before: {results['load_before'][0]:.1f} on {os.cpu_count()} CPUs)\n")
    runs = [r for r in results.values() if isinstance(r, dict) and "label" in r and r.get("p99_ms") is not None]
    if runs:
        _print_runs(runs)
    if results.get("ab"):
        print(f"\n## POST fit, open loop {args.ab_rate:g} req/s, {args.clients} clients: API keys off and on "
              f"alternately, a fresh API process each run\n")
        _print_runs(results["ab"])
    if "scaling" in results:
        s = results["scaling"]
        print(f"\n## Worker scaling: {s['jobs']} fits ({s['fit']})\n")
        print("| workers | jobs/min | span s | mean run s | failed |")
        print("|---|---|---|---|---|")
        for n in (1, 2):
            r = s.get(f"{n}_workers")
            if r:
                print(f"| {n} | {r['jobs_per_minute']:.1f} | {r['span_seconds']:.1f} | {r['mean_run_seconds']:.2f} | "
                      f"{r['failed']} |")
        if s.get("1_workers") and s.get("2_workers"):
            print(f"\nspeed-up 2 vs 1 workers: {s['2_workers']['jobs_per_minute'] / s['1_workers']['jobs_per_minute']:.2f}x")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--clients", type=int, default=50)
    ap.add_argument("--seconds", type=int, default=10, help="duration of each closed-loop run, shortest open-loop run")
    ap.add_argument("--requests", type=int, default=3000,
                    help="requests per open-loop run (it lasts requests / rate seconds): enough for a p99 that "
                         "a re-run reproduces (its 95 %% confidence interval is printed)")
    ap.add_argument("--warmup", type=float, default=3.0, help="seconds of the same load before each open-loop run, "
                                                             "not counted")
    ap.add_argument("--uvicorn-workers", type=int, default=2,
                    help="API processes (default 2: what docker-compose.yml deploys; facefit serve's own default is 1)")
    ap.add_argument("--rates", type=lambda t: [float(x) for x in t.split(",") if x], default=[50.0, 100.0],
                    help="total request rates of the paced runs, comma-separated (empty: none)")
    ap.add_argument("--skip-latency", action="store_true", help="only the worker-scaling runs")
    ap.add_argument("--jobs", type=int, default=8, help="fits per worker-scaling run (0: skip)")
    ap.add_argument("--fit", default="method=ga,population=32,generations=20,seed=0",
                    help="fit fields for the scaling runs")
    ap.add_argument("--model-dir", help="models for the API/workers (default: a synthetic test model)")
    ap.add_argument("--api-keys", action="store_true", help="keys on: 20 configured keys, every request sends one "
                                                            "(per-key limit raised so no request is refused)")
    ap.add_argument("--ab", type=int, default=0, metavar="ROUNDS",
                    help="instead of the other runs: POST open loop at --ab-rate with keys off and on, ROUNDS "
                         "times in ABBA order (a fresh API process each run), for a fair comparison on a loaded machine")
    ap.add_argument("--ab-rate", type=float, default=50.0)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "service.json"))
    args = ap.parse_args(argv)
    if shutil.which("wrk") is None:
        print("wrk is not installed (apt-get install -y wrk)", file=sys.stderr)
        return 2

    work = Path(tempfile.mkdtemp(prefix="facefit-bench-"))
    model_dir = args.model_dir
    if model_dir is None:
        model_dir = work / "models"
        subprocess.run([sys.executable, "-c", "import sys; from engine.model import synthetic_model; "
                        "synthetic_model().save(sys.argv[1])", str(Path(model_dir) / "default.npz")], check=True)
    server = RedisServer(persist=False).start()
    name = unique_name("bench")
    env = {"FACEFIT_REDIS_URL": server.url, "FACEFIT_MODEL_DIR": str(model_dir), "FACEFIT_QUEUE_NAME": name,
           "FACEFIT_KEY_PREFIX": name, "FACEFIT_WORKERS": str(args.uvicorn_workers),
           "FACEFIT_MAX_QUEUED_JOBS": str(10**8), "FACEFIT_RESULT_TTL": "600", "FACEFIT_QUEUED_TTL": "600"}
    keys = [uuid.uuid4().hex for _ in range(20)]
    keys_env = {"FACEFIT_API_KEYS": ",".join(keys), "FACEFIT_MAX_ACTIVE_FITS_PER_KEY": str(10**8)}
    keys_auth = {"Authorization": f"Bearer {keys[-1]}"}  # the last: every configured digest is compared anyway
    auth: dict[str, str] = keys_auth if args.api_keys else {}
    if args.api_keys:
        env.update(keys_env)
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    dev = _shared() / "data" / "benchmark" / "dev"
    image, pts = (dev / "face_00_frontal.jpg").read_bytes(), (dev / "face_00_frontal.pts").read_bytes()
    body, boundary = multipart_body(image, pts, {"method": "ga", "generations": "5"})
    body_file = work / "body.bin"
    body_file.write_bytes(body)
    if args.ab:
        try:
            results = {"clients": args.clients, "cpus": os.cpu_count(), "ab": _ab_runs(
                args, {k: v for k, v in env.items() if k not in keys_env}, keys_env, keys_auth, body, boundary, work,
                redis.Redis.from_url(server.url))}
        finally:
            server.close()
            shutil.rmtree(work, ignore_errors=True)
        _print_report(args, results)
        return _write(args, results)
    api = start_api(env, port, work / "api.log")
    results: dict = {"uvicorn_workers": args.uvicorn_workers, "clients": args.clients, "api_keys": args.api_keys,
                     "cpus": os.cpu_count(), "load_before": os.getloadavg()}
    conn = redis.Redis.from_url(server.url)
    procs: list[WorkerProcess] = []
    try:
        import urllib.request

        req = urllib.request.Request(f"{base}/v1/fits", data=body, method="POST",
                                     headers={"Content-Type": f"multipart/form-data; boundary={boundary}", **auth})
        post_env = {"FACEFIT_BENCH_BODY": str(body_file), "FACEFIT_BENCH_BOUNDARY": boundary}

        def fresh_status_url() -> str:
            conn.flushdb()  # the private server: drop the previous run's thousands of submissions
            return f"{base}/v1/fits/{json.load(urllib.request.urlopen(req))['id']}"

        if not args.skip_latency:
            for rate in args.rates:
                status_url = fresh_status_url()
                get = _http_request("GET", status_url.removeprefix(base), port, headers=auth)
                post = _http_request("POST", "/v1/fits", port, body, f"multipart/form-data; boundary={boundary}",
                                     headers=auth)
                for kind, request in (("get", get), ("post", post)):
                    label = f"{'GET status' if kind == 'get' else 'POST fit'}, open loop {rate:g} req/s"
                    results[f"{kind}_paced_{rate:g}"] = _open_loop(args, api.pid, label, port, request, rate)
            status_url = fresh_status_url()
            results["get_closed"] = _measured(api.pid, "GET status, closed loop (wrk)", lambda: run_wrk(
                status_url, args.clients, args.seconds, headers=auth))
            results["post_closed"] = _measured(api.pid, "POST fit, closed loop (wrk)", lambda: run_wrk(
                f"{base}/v1/fits", args.clients, args.seconds, LUA, post_env, headers=auth))
        from rq import Queue

        Queue(name, connection=conn).empty()  # drop the thousands of benchmark submissions
        if args.jobs > 0:
            fields = dict(kv.split("=", 1) for kv in args.fit.split(","))
            fit_body, fit_boundary = multipart_body(image, pts, fields)
            wenv = {**env, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
                    "NUMBA_NUM_THREADS": "1"}
            results["scaling"] = {"fit": fields, "jobs": args.jobs}
            for n_workers in (1, 2):
                while len(procs) < n_workers:
                    procs.append(WorkerProcess(wenv, unique_name(f"bw{len(procs)}"), work / f"w{len(procs)}.log")
                                 .start())
                for p in procs:
                    p.wait_registered(conn, name, 120)
                ids = []
                for _ in range(args.jobs):
                    req = urllib.request.Request(f"{base}/v1/fits", data=fit_body, method="POST", headers={
                        "Content-Type": f"multipart/form-data; boundary={fit_boundary}", **auth})
                    ids.append(json.load(urllib.request.urlopen(req))["id"])

                def all_done():
                    docs = [json.load(urllib.request.urlopen(urllib.request.Request(f"{base}/v1/fits/{i}",
                                                                                    headers=auth))) for i in ids]
                    return all(d["status"] in ("succeeded", "failed", "cancelled") for d in docs) and docs

                docs = wait_for(all_done, 1800, 0.5, "the scaling jobs")
                failed = [d for d in docs if d["status"] != "succeeded"]
                jpm, span = jobs_per_minute(conn, name, ids)
                results["scaling"][f"{n_workers}_workers"] = {"jobs_per_minute": jpm, "span_seconds": span,
                                                              "failed": len(failed),
                                                              "mean_run_seconds": statistics.mean(
                                                                  d["timings"]["run_seconds"] for d in docs)}
        results["load_after"] = os.getloadavg()
    finally:
        for p in procs:
            p.stop()
        api.terminate()
        api.wait(10)
        server.close()
        shutil.rmtree(work, ignore_errors=True)

    _print_report(args, results)
    return _write(args, results)


def _write(args, results: dict) -> int:
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    for r in results.values():
        if isinstance(r, dict):
            r.pop("raw", None)
    out.write_text(json.dumps(results, indent=1, default=str))
    print(f"\nwrote {out}")
    return 0


def _open_loop(args, pid: int, label: str, port: int, request: bytes, rate: float) -> dict:
    """One open-loop run of ``args.requests`` requests at ``rate``, after ``args.warmup`` seconds of the same load."""
    if args.warmup > 0:
        asyncio.run(_paced("127.0.0.1", port, request, args.clients, rate, args.warmup, seed=1))
    seconds = max(float(args.seconds), args.requests / rate)
    return _measured(pid, label, lambda: asyncio.run(_paced("127.0.0.1", port, request, args.clients, rate, seconds)))


def _ab_runs(args, env: dict, keys_env: dict, keys_auth: dict, body: bytes, boundary: str, work: Path,
             conn) -> list[dict]:
    """POST open loop at ``args.ab_rate``, keys off/on, ``args.ab`` rounds; a fresh API process each run."""
    runs = []
    for round_ in range(1, args.ab + 1):
        for keys_on in ((False, True) if round_ % 2 else (True, False)):  # ABBA: a load trend favours neither
            conn.flushdb()
            port = free_port()
            api = start_api({**env, **(keys_env if keys_on else {})}, port, work / "api.log")
            try:
                post = _http_request("POST", "/v1/fits", port, body, f"multipart/form-data; boundary={boundary}",
                                     headers=keys_auth if keys_on else {})
                label = f"keys {'on' if keys_on else 'off'}, round {round_}"
                runs.append({**_open_loop(args, api.pid, label, port, post, args.ab_rate), "api_keys": keys_on})
            finally:
                api.terminate()
                api.wait(10)
    return runs


if __name__ == "__main__":
    sys.exit(main())
