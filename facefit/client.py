"""``facefit fit PHOTO... --server URL``: the same fit on a running facefit service, over its HTTP API.

The client follows the published contract (``openapi/openapi.json``): ``POST /v1/fits`` with the photos,
their landmarks and the options the API takes, ``GET`` the status URL until the fit ends (the progress
bar of a local fit follows it), then ``GET`` every result the status links to into ``--out`` — the
files a local fit writes. It is not engine code and uses only the standard library (and tqdm, through
the local fit's progress bar), so it imports neither numpy nor the web framework.

Errors: a problem document of the service (RFC 9457) is printed as its title and detail, a fit that
failed on the service as its error; ``facefit fit: error: …`` on stderr, exit status 2 for what the
user can fix (a 4xx answer, a photo the engine refused), 1 for trouble on the service's side (5xx,
no answer, a lost worker).
"""

from __future__ import annotations

import argparse
import functools
import json
import mimetypes
import os
import socket
import sys
import time
import urllib.error
import urllib.parse
import urllib.request
import uuid
from pathlib import Path
from types import SimpleNamespace
from typing import Any

#: Environment variable holding the API key when ``--api-key`` is not given.
API_KEY_ENV = "FACEFIT_API_KEY"
#: Seconds one HTTP request may take before the client gives up (``FACEFIT_CLIENT_TIMEOUT``).
TIMEOUT_ENV, DEFAULT_TIMEOUT = "FACEFIT_CLIENT_TIMEOUT", 30.0
#: Seconds between two status requests while the fit runs (``FACEFIT_CLIENT_POLL_INTERVAL``).
POLL_ENV, DEFAULT_POLL = "FACEFIT_CLIENT_POLL_INTERVAL", 0.5

#: The local options ``POST /v1/fits`` takes, as ``(attribute of the parsed arguments, form field)``.
FORM_OPTIONS = (("method", "method"), ("population", "population"), ("generations", "generations"),
                ("iterations", "iterations"), ("seed", "seed"), ("time_limit", "time_limit"),
                ("texture", "texture"))
#: Local options the API does not take, with why (the service decides them).
NOT_IN_API = {"focal": ("--focal", "the service reads the focal length from the photo's EXIF or estimates it"),
              "landmark_convention": ("--landmark-convention", "the service uses the default convention"),
              "max_pixels": ("--max-pixels", "the service has its own limit (FACEFIT_MAX_PIXELS, GET /v1/info)"),
              "threads": ("--threads", "the service's workers choose (FACEFIT_FIT_THREADS)")}
#: Links of a status document that are not results.
NOT_RESULTS = ("self", "erase", "cancel")

EXIT_USAGE, EXIT_SERVICE, EXIT_INTERRUPTED = 2, 1, 130


class ClientError(Exception):
    """A fit on the service that could not be done: ``str(exc)`` says why, ``exit_code`` is the
    command's exit status (2: the user can fix it, 1: trouble on the service's side)."""

    def __init__(self, message: str, exit_code: int = EXIT_USAGE):
        super().__init__(message)
        self.exit_code = exit_code


class ServiceProblem(ClientError):
    """An error answer of the service: its ``status``, the problem document's ``title`` and ``detail``."""

    def __init__(self, status: int, title: str, detail: str, problem: dict | None = None):
        super().__init__(f"{title}: {detail} (HTTP {status})" if detail else f"{title} (HTTP {status})",
                         EXIT_USAGE if 400 <= status < 500 else EXIT_SERVICE)
        self.status, self.title, self.detail, self.problem = status, title, detail, problem or {}


def _seconds(name: str, default: float) -> float:
    raw = os.environ.get(name)
    if raw is None or not raw.strip():
        return default
    try:
        value = float(raw)
    except ValueError:
        value = -1.0
    if not value > 0:
        raise ClientError(f"{name} must be a positive number of seconds, not {raw!r}")
    return value


class FitClient:
    """The facefit service's fit API, over HTTP (standard library only).

    Parameters
    ----------
    server : str
        The service's base URL, ``http://host:port`` (a path prefix, e.g. behind a reverse proxy, is kept).
    api_key : str, optional
        Sent as ``Authorization: Bearer KEY`` (for a deployment with API keys).
    timeout : float
        Seconds one request may take.

    Raises
    ------
    ClientError
        ``server`` is not an http(s) URL.
    """

    def __init__(self, server: str, api_key: str | None = None, timeout: float = DEFAULT_TIMEOUT):
        parts = urllib.parse.urlsplit(server.strip())
        if parts.scheme not in ("http", "https") or not parts.netloc:
            raise ClientError(f"--server must be the service's http:// or https:// URL "
                              f"(e.g. http://127.0.0.1:8000), not {server!r}")
        self.base = urllib.parse.urlunsplit((parts.scheme, parts.netloc, parts.path.rstrip("/"), "", ""))
        self.api_key = api_key or None
        self.timeout = timeout

    def url(self, path: str) -> str:
        """The absolute URL of an API path (``/v1/…``, as the service's links are written)."""
        if path.startswith(("http://", "https://")):
            return path
        return self.base + "/" + path.lstrip("/")

    def request(self, method: str, path: str, body: bytes | None = None,
                headers: dict[str, str] | None = None) -> tuple[int, dict[str, str], bytes]:
        """One request; ``(status, headers, body)`` of a 2xx answer.

        Raises
        ------
        ServiceProblem
            The service answered with an error (its problem document's title and detail).
        ClientError
            No answer: connection refused, name not found, timeout.
        """
        url = self.url(path)
        head = {"Accept": "application/json, application/problem+json", "User-Agent": "facefit-client"}
        head.update(headers or {})
        if self.api_key:
            head["Authorization"] = f"Bearer {self.api_key}"
        req = urllib.request.Request(url, data=body, headers=head, method=method)
        try:
            with urllib.request.urlopen(req, timeout=self.timeout) as answer:
                return answer.status, dict(answer.headers.items()), answer.read()
        except urllib.error.HTTPError as exc:
            with exc:
                raise _problem(exc.code, exc.reason, exc.headers.get("Content-Type", ""), exc.read(), url) from None
        except urllib.error.URLError as exc:
            raise self._unreachable(exc.reason) from None
        except (TimeoutError, socket.timeout, ConnectionError) as exc:  # while reading the answer
            raise self._unreachable(exc) from None

    def _unreachable(self, reason) -> ClientError:
        if isinstance(reason, (TimeoutError, socket.timeout)):
            why = f"did not answer within {self.timeout:g} s ({TIMEOUT_ENV} sets how long to wait)"
        elif isinstance(reason, ConnectionRefusedError):
            why = "refused the connection: is `facefit serve` running there, on that port?"
        elif isinstance(reason, socket.gaierror):
            why = f"cannot be found ({reason.strerror or reason}): check the host name"
        else:
            why = f"cannot be reached ({getattr(reason, 'strerror', None) or reason})"
        return ClientError(f"the facefit service at {self.base} {why}", EXIT_SERVICE)

    def json(self, method: str, path: str, body: bytes | None = None,
             headers: dict[str, str] | None = None) -> dict[str, Any]:
        """A request whose answer is a JSON object."""
        status, _, data = self.request(method, path, body, headers)
        try:
            doc = json.loads(data)
        except ValueError:
            doc = None
        if not isinstance(doc, dict):
            raise ClientError(f"{self.url(path)} answered HTTP {status} without a JSON object; is {self.base} "
                              "a facefit service?", EXIT_SERVICE)
        return doc

    def submit(self, photos: list[tuple[str, bytes]], landmarks: list[tuple[str, bytes] | str] | None = None,
               fields: dict[str, Any] | None = None) -> dict[str, Any]:
        """``POST /v1/fits``: the photos of one person, fitted together.

        Parameters
        ----------
        photos : list of (file name, bytes)
            JPEG, PNG or WebP; the service sniffs the content.
        landmarks : list, optional
            One per photo, in order: ``(file name, bytes)`` of a ``.pts`` or JSON file, or ``"detect"``
            / ``"none"``; None lets the service detect them all.
        fields : dict, optional
            The other form fields (``method``, ``population``, …; None values are left out).

        Returns
        -------
        dict
            The ``202`` answer: ``id``, ``status``, ``status_url``, ``links``.
        """
        parts: list[tuple[str, bytes, str | None, str | None]] = []
        for name, data in photos:
            parts.append(("image", data, name, mimetypes.guess_type(name)[0] or "application/octet-stream"))
        for mark in landmarks or []:
            if isinstance(mark, str):
                parts.append(("landmarks", mark.encode(), None, None))
            else:
                name, data = mark
                kind = "application/json" if name.lower().endswith(".json") else "text/plain"
                parts.append(("landmarks", data, name, kind))
        for key, value in (fields or {}).items():
            if value is not None:
                text = ("true" if value else "false") if isinstance(value, bool) else str(value)
                parts.append((key, text.encode(), None, None))
        body, content_type = multipart(parts)
        doc = self.json("POST", "/v1/fits", body, {"Content-Type": content_type})
        if "id" not in doc or "status_url" not in doc:
            raise ClientError(f"{self.base} accepted the photos but did not say where to follow the fit "
                              f"(no id / status_url in {sorted(doc)}); is it a facefit service?", EXIT_SERVICE)
        return doc

    def status(self, status_url: str) -> dict[str, Any]:
        """``GET /v1/fits/{id}``: the fit's status document."""
        return self.json("GET", status_url)

    def download(self, url: str) -> bytes:
        """One result file's bytes."""
        return self.request("GET", url)[2]

    def cancel(self, job_id: str) -> None:
        """``POST /v1/fits/{id}/cancel`` (a fit already over is left as it is)."""
        try:
            self.request("POST", f"/v1/fits/{job_id}/cancel")
        except ServiceProblem as exc:
            if exc.status != 409:
                raise


def multipart(parts) -> tuple[bytes, str]:
    """A ``multipart/form-data`` body of ``(name, bytes, file name or None, content type or None)`` parts,
    and its content type."""
    boundary = f"facefit-{uuid.uuid4().hex}"
    chunks = []
    for name, data, filename, content_type in parts:
        head = f'--{boundary}\r\nContent-Disposition: form-data; name="{_quoted(name)}"'
        if filename is not None:
            head += f'; filename="{_quoted(filename)}"'
        head += "\r\n" + (f"Content-Type: {content_type}\r\n" if content_type else "") + "\r\n"
        chunks += [head.encode("utf-8"), data, b"\r\n"]
    chunks.append(f"--{boundary}--\r\n".encode())
    return b"".join(chunks), f"multipart/form-data; boundary={boundary}"


def _quoted(text: str) -> str:
    """A form-data name or file name as browsers write it (HTML's rule: quote, CR and LF escaped)."""
    return text.replace('"', "%22").replace("\r", "%0D").replace("\n", "%0A")


def _problem(status: int, reason: str, content_type: str, data: bytes, url: str) -> ServiceProblem:
    """The service's problem document as an exception; a plain error page (a proxy's) as its status."""
    doc = None
    if "json" in content_type:
        try:
            doc = json.loads(data)
        except ValueError:
            doc = None
    if isinstance(doc, dict) and (doc.get("title") or doc.get("detail")):
        return ServiceProblem(status, str(doc.get("title") or reason), str(doc.get("detail") or ""), doc)
    text = " ".join(data[:300].decode("utf-8", "replace").split())
    return ServiceProblem(status, reason or "Error", f"{url} answered {text!r}" if text else f"from {url}")


# ---------------------------------------------------------------------- the command
def register(subparsers) -> None:
    """Add ``--server`` and ``--api-key`` to the ``fit`` sub-command (registered by ``engine.cli``)."""
    fit = subparsers.choices.get("fit")
    if fit is None:      # the engine's command is not there: nothing to extend
        return
    group = fit.add_argument_group(
        "on a facefit service",
        "Send the photos to a running service (facefit serve + workers) instead of fitting here; the same "
        "files are written into --out. --model then names one of the service's models (GET /v1/models); "
        "--focal, --landmark-convention, --max-pixels and --threads are the service's to decide and refused.")
    group.add_argument("--server", metavar="URL", default=None,
                       help="the service's base URL, e.g. http://127.0.0.1:8000")
    group.add_argument("--api-key", metavar="KEY", default=None,
                       help=f"the service's API key, sent as 'Authorization: Bearer KEY' (default: ${API_KEY_ENV})")
    fit.set_defaults(func=functools.partial(_fit, fit.get_default("func")))


def _fit(local, args: argparse.Namespace) -> int:
    if args.server is None:
        if args.api_key is not None:
            print("facefit fit: error: --api-key goes with --server URL (a local fit needs no key)", file=sys.stderr)
            return EXIT_USAGE
        return local(args)
    return run(args)


def run(args: argparse.Namespace) -> int:
    """``facefit fit … --server URL``: submit, follow, download; the exit status."""
    try:
        return _run(args)
    except ClientError as exc:
        print(f"facefit fit: error: {exc}", file=sys.stderr)
        return exc.exit_code


def _form(args: argparse.Namespace) -> tuple[list, list | None, dict[str, Any]]:
    """The photos, landmarks and fields of the POST for the parsed ``facefit fit`` arguments."""
    refused = [(flag, why) for attr, (flag, why) in NOT_IN_API.items() if getattr(args, attr, None) is not None]
    if refused:
        one = len(refused) == 1
        raise ClientError(f"{' and '.join(f for f, _ in refused)} {'is not an option' if one else 'are not options'} "
                          f"of the service's API ({'; '.join(f'{f}: {why}' for f, why in refused)}); leave "
                          f"{'it' if one else 'them'} out, or fit here without --server")
    photos = []
    for path in args.photo:
        if not Path(path).is_file():
            raise ClientError(f"no such image file: {path}")
        photos.append((Path(path).name, Path(path).read_bytes()))
    landmarks: list | None = None
    if args.no_landmarks:
        landmarks = ["none"] * len(photos)
    elif args.landmarks is not None:
        if len(args.landmarks) != len(photos):
            raise ClientError(f"{len(args.landmarks)} landmark files for {len(photos)} photos: give one per "
                              "photo, in the same order ('detect' or 'none' for a photo without a file)")
        landmarks = []
        for path in args.landmarks:
            if str(path) in ("detect", "none"):
                landmarks.append(str(path))
            elif not Path(path).is_file():
                raise ClientError(f"no such landmarks file: {path}")
            else:
                landmarks.append((Path(path).name, Path(path).read_bytes()))
    fields: dict[str, Any] = {field: getattr(args, attr) for attr, field in FORM_OPTIONS}
    if args.model is not None:
        name = str(args.model)
        if "/" in name or os.sep in name or name.endswith(".npz"):
            raise ClientError(f"with --server, --model names one of the service's models (GET /v1/models), "
                              f"not a file: {name}")
        fields["model"] = name
    if args.same_moment:
        fields["same_moment"] = True
    if getattr(args, "keep_all_photos", False):
        fields["keep_all_photos"] = True
    return photos, landmarks, fields


def _run(args: argparse.Namespace) -> int:
    from engine.cli import ProgressBar

    client = FitClient(args.server, args.api_key or os.environ.get(API_KEY_ENV), _seconds(TIMEOUT_ENV, DEFAULT_TIMEOUT))
    poll = _seconds(POLL_ENV, DEFAULT_POLL)
    photos, landmarks, fields = _form(args)
    accepted = client.submit(photos, landmarks, fields)
    job_id = accepted["id"]
    progress = ProgressBar(enabled=not args.quiet, method=args.method)
    try:
        doc = _follow(client, accepted["status_url"], progress, poll)
    except KeyboardInterrupt:
        progress.close()
        client.cancel(job_id)
        print(f"facefit fit: cancelled fit {job_id} on {client.base}", file=sys.stderr)
        return EXIT_INTERRUPTED
    except ClientError as exc:
        raise ClientError(f"{exc}; fit {job_id} may still be going on: {client.url(accepted['status_url'])}",
                          exc.exit_code) from None
    finally:
        progress.close()
    if doc["status"] != "succeeded":
        raise _ended_badly(doc, job_id)
    paths = _download(client, doc, Path(args.out))
    for warning in doc.get("warnings") or []:
        print(f"facefit fit: warning: {warning}", file=sys.stderr)
    summary = doc.get("result") or {}
    energy, seconds = summary.get("energy"), summary.get("seconds")
    print(f"fitted {' + '.join(map(str, args.photo))} with {doc.get('method') or args.method} on {client.base} in "
          f"{_number(seconds, '.2f')} s (E = {_number(energy, '.6g')}, {summary.get('evaluations', '?')} evaluations; "
          f"fit {job_id})")
    for name, path in paths.items():
        print(f"  {name:12s} {path}")
    return 0


def _follow(client: FitClient, status_url: str, progress, poll: float) -> dict[str, Any]:
    """Poll the status until the fit ends, driving the progress bar; the last status document."""
    shown = None
    while True:
        doc = client.status(status_url)
        state = doc.get("status")
        if (state == "queued") != (shown == "queued"):
            progress.state("queued" if state == "queued" else None)
        shown = state
        if doc.get("progress"):
            p = doc["progress"]
            progress(SimpleNamespace(fraction=p.get("fraction"), best_energy=p.get("best_energy"),
                                     iteration=p.get("iteration")))
        if state in ("succeeded", "failed", "cancelled"):
            return doc
        time.sleep(poll)


def _ended_badly(doc: dict[str, Any], job_id: str) -> ClientError:
    if doc["status"] == "cancelled":
        return ClientError(f"fit {job_id} was cancelled on the service", EXIT_SERVICE)
    error = doc.get("error") or {}
    # the engine refused the photo (no face found, …): the user can fix that; anything else is the service's
    fixable = str(error.get("type", "")).endswith(":fit-input")
    title, detail = error.get("title") or "Fit failed", error.get("detail") or "the service gave no reason"
    return ClientError(f"{title}: {detail}", EXIT_USAGE if fixable else EXIT_SERVICE)


def _download(client: FitClient, doc: dict[str, Any], out: Path) -> dict[str, Path]:
    """Every result the status links to, written into ``out`` under its own name (mesh.glb, …)."""
    links = {k: v for k, v in (doc.get("links") or {}).items() if k not in NOT_RESULTS}
    if not links:
        raise ClientError(f"fit {doc.get('id')} succeeded but the service lists no results to download",
                          EXIT_SERVICE)
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    for url in links.values():
        name = urllib.parse.unquote(urllib.parse.urlsplit(url).path.rsplit("/", 1)[-1])
        if not name or name in (".", "..") or "/" in name or os.sep in name:
            raise ClientError(f"the service linked a result with no usable file name: {url}", EXIT_SERVICE)
        paths[name] = out / name
        paths[name].write_bytes(client.download(url))
    return paths


def _number(value, spec: str) -> str:
    return format(value, spec) if isinstance(value, (int, float)) else "?"


__all__ = ["FitClient", "ClientError", "ServiceProblem", "multipart", "register", "run", "API_KEY_ENV"]
