"""A stand-in Hugging Face Hub on 127.0.0.1 that serves one dataset repository from a folder.

It speaks the part of the Hub's HTTP protocol that ``huggingface_hub`` uses for
``HfApi.dataset_info``, ``HfApi.list_repo_tree`` and ``hf_hub_download`` (read from
huggingface_hub's ``hf_api.py``, ``file_download.py`` and ``utils/_http.py``):

* ``GET /api/datasets/<repo>/revision/<rev>``: ``{"id", "sha", ...}``.
* ``GET /api/datasets/<repo>/tree/<rev>[/<path, %2F-quoted>]?recursive=&expand=``: the tree
  entries (``type``, ``oid``, ``size``, ``path``, ``lfs {oid, size, pointerSize}``), paginated
  with a ``Link: <...>; rel="next"`` header (``page_size`` entries a page).
* ``HEAD``/``GET /datasets/<repo>/resolve/<rev>/<path>``: regular files answer 200 with
  ``ETag`` (the git blob id), ``X-Repo-Commit`` and ``Content-Length``; LFS files (``.parquet``,
  ``.mp4``, as the Hub's ``.gitattributes`` makes them) answer 302 to ``/cdn/<sha256>/<path>``
  on a second loopback host (127.0.0.2, as the Hub's CDN is another host)
  with ``X-Linked-Etag``, ``X-Linked-Size`` and ``X-Repo-Commit``, like the Hub's CDN
  redirect.
* ``GET /cdn/<sha256>/<path>``: the bytes, with ``Range`` support.
* Errors carry ``X-Error-Code`` (``RepoNotFound``, ``RevisionNotFound``, ``EntryNotFound``) as
  the Hub does, so huggingface_hub raises its own error classes.

Every request is recorded (method, path, Authorization header). ``fail_after_bodies = N`` makes
every file body after the N-th answer 500 (a server failing mid-run). The server runs in a
daemon thread per host; :meth:`FakeHub.close` stops them. It never contacts anything else.
"""

from __future__ import annotations

import hashlib
import json
import threading
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, quote, unquote, urlsplit

LFS_SUFFIXES = (".parquet", ".mp4")


def _git_sha1(data: bytes) -> str:
    return hashlib.sha1(b"blob %d\0" % len(data) + data, usedforsecurity=False).hexdigest()


@dataclass(frozen=True)
class _File:
    path: str
    data: bytes
    oid: str
    sha256: str | None
    pointer_size: int

    def entry(self) -> dict[str, Any]:
        e: dict[str, Any] = {
            "type": "file",
            "oid": self.oid,
            "size": len(self.data),
            "path": self.path,
        }
        if self.sha256 is not None:
            e["lfs"] = {
                "oid": self.sha256,
                "size": len(self.data),
                "pointerSize": self.pointer_size,
            }
        return e


def _load(folder: Path) -> dict[str, _File]:
    out: dict[str, _File] = {}
    for p in sorted(folder.rglob("*")):
        if not p.is_file():
            continue
        rel = p.relative_to(folder).as_posix()
        data = p.read_bytes()
        if rel.endswith(LFS_SUFFIXES):
            sha = hashlib.sha256(data).hexdigest()
            pointer = (
                f"version https://git-lfs.github.com/spec/v1\noid sha256:{sha}\nsize {len(data)}\n"
            )
            out[rel] = _File(rel, data, _git_sha1(pointer.encode()), sha, len(pointer))
        else:
            out[rel] = _File(rel, data, _git_sha1(data), None, 0)
    return out


class FakeHub:
    """Serve ``folder`` as dataset ``repo_id`` at ``commit`` on ``http://127.0.0.1:<port>``.

    Args:
        folder: The repository's files (the folder holding ``Surgical/``).
        repo_id: ``owner/name``.
        commit: 40-hex commit id served for ``main`` and for itself.
        page_size: Tree entries per page.
        token: When set, every request must carry ``Authorization: Bearer <token>`` (a gated
            repository); others get 401.
    """

    def __init__(
        self,
        folder: Path,
        repo_id: str,
        *,
        commit: str = "0123456789abcdef0123456789abcdef01234567",
        page_size: int = 1000,
        token: str | None = None,
    ) -> None:
        self.repo_id = repo_id
        self.commit = commit
        self.page_size = page_size
        self.token = token
        self.files = _load(folder)
        self.by_sha = {f.sha256: f for f in self.files.values() if f.sha256}
        self.requests: list[tuple[str, str, str | None]] = []
        self.fail_after_bodies: int | None = None
        self.bodies_served = 0
        self._lock = threading.Lock()
        hub = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, format: str, *args: Any) -> None:  # silence stderr
                return

            def do_GET(self) -> None:
                hub._handle(self, "GET")

            def do_HEAD(self) -> None:
                hub._handle(self, "HEAD")

        # the Hub on 127.0.0.1, its "CDN" on another host of the loopback range, as the real CDN
        # is another host (huggingface_hub then stops at the redirect and reads its headers)
        self._servers = [
            ThreadingHTTPServer((host, 0), Handler) for host in ("127.0.0.1", "127.0.0.2")
        ]
        self._threads = []
        for srv in self._servers:
            srv.daemon_threads = True
            srv.timeout = 5
            t = threading.Thread(target=srv.serve_forever, daemon=True)
            t.start()
            self._threads.append(t)
        self.url = f"http://127.0.0.1:{self._servers[0].server_address[1]}"
        self.cdn_url = f"http://127.0.0.2:{self._servers[1].server_address[1]}"

    def close(self) -> None:
        """Stop serving and join the threads (bounded)."""
        for srv in self._servers:
            srv.shutdown()
            srv.server_close()
        for t in self._threads:
            t.join(timeout=10)

    def body_gets(self) -> list[str]:
        """Paths whose bytes were requested with GET (resolve of regular files, CDN of LFS)."""
        out = []
        for method, path, _ in self.requests:
            if method != "GET":
                continue
            if path.startswith("/cdn/"):
                out.append(unquote(urlsplit(path).path.split("/", 3)[3]))
            elif "/resolve/" in path:
                rel = unquote(urlsplit(path).path.split("/resolve/", 1)[1].split("/", 1)[1])
                f = self.files.get(rel)
                if f is not None and f.sha256 is None:
                    out.append(rel)
        return out

    # -- protocol ---------------------------------------------------------------------------
    def _send(
        self,
        h: BaseHTTPRequestHandler,
        method: str,
        status: int,
        body: bytes = b"",
        headers: dict[str, str] | None = None,
    ) -> None:
        h.send_response(status)
        hdrs = {"Content-Length": str(len(body)), **(headers or {})}
        for k, v in hdrs.items():
            h.send_header(k, v)
        h.end_headers()
        if method == "GET" and body:
            h.wfile.write(body)

    def _error(
        self, h: BaseHTTPRequestHandler, method: str, status: int, code: str, msg: str
    ) -> None:
        body = json.dumps({"error": msg}).encode()
        self._send(h, method, status, body, {"X-Error-Code": code, "X-Error-Message": msg,
                                             "Content-Type": "application/json"})  # fmt: skip

    def _json(
        self,
        h: BaseHTTPRequestHandler,
        method: str,
        obj: Any,
        headers: dict[str, str] | None = None,
    ) -> None:
        self._send(
            h,
            method,
            200,
            json.dumps(obj).encode(),
            {"Content-Type": "application/json", **(headers or {})},
        )

    def _handle(self, h: BaseHTTPRequestHandler, method: str) -> None:
        auth = h.headers.get("Authorization")
        with self._lock:
            self.requests.append((method, h.path, auth))
        if self.token is not None and auth != f"Bearer {self.token}":
            self._error(h, method, 401, "GatedRepo", "Access to this repository is restricted")
            return
        parts = urlsplit(h.path)
        path = parts.path
        query = parse_qs(parts.query)
        api = f"/api/datasets/{self.repo_id}/"
        resolve = f"/datasets/{self.repo_id}/resolve/"
        if path.startswith("/cdn/"):
            self._cdn(h, method, path[len("/cdn/") :])
        elif path.startswith(api + "revision/"):
            rev = unquote(path[len(api + "revision/") :])
            if not self._rev_ok(h, method, rev):
                return
            self._json(h, method, {"id": self.repo_id, "sha": self.commit, "private": False,
                                   "siblings": [{"rfilename": p} for p in sorted(self.files)]})  # fmt: skip
        elif path.startswith(api + "tree/"):
            rest = path[len(api + "tree/") :]
            rev, _, sub = rest.partition("/")
            if not self._rev_ok(h, method, unquote(rev)):
                return
            self._tree(h, method, unquote(sub), query)
        elif path.startswith(resolve):
            rev, _, rel = path[len(resolve) :].partition("/")
            if not self._rev_ok(h, method, unquote(rev)):
                return
            self._resolve(h, method, unquote(rel))
        elif path.startswith(("/api/datasets/", "/datasets/")):
            self._error(h, method, 404, "RepoNotFound", "Repository not found")
        else:
            self._error(h, method, 404, "EntryNotFound", "not found")

    def _rev_ok(self, h: BaseHTTPRequestHandler, method: str, rev: str) -> bool:
        if rev in ("main", self.commit):
            return True
        self._error(h, method, 404, "RevisionNotFound", f"Invalid rev id: {rev}")
        return False

    def _tree(
        self, h: BaseHTTPRequestHandler, method: str, sub: str, query: dict[str, list[str]]
    ) -> None:
        recursive = query.get("recursive", ["false"])[0].lower() == "true"
        prefix = sub.strip("/") + "/" if sub.strip("/") else ""
        if prefix and not any(p.startswith(prefix) for p in self.files):
            self._error(h, method, 404, "EntryNotFound", f"{sub} does not exist on {self.commit}")
            return
        entries: list[dict[str, Any]] = []
        dirs: set[str] = set()
        for p in sorted(self.files):
            if not p.startswith(prefix):
                continue
            rest = p[len(prefix) :]
            segs = rest.split("/")
            for i in range(1, len(segs)):
                d = prefix + "/".join(segs[:i])
                if (recursive or i == 1) and d not in dirs:
                    dirs.add(d)
                    entries.append(
                        {"type": "directory", "oid": _git_sha1(d.encode()), "size": 0, "path": d}
                    )
            if recursive or len(segs) == 1:
                entries.append(self.files[p].entry())
        start = int(query.get("cursor", ["0"])[0])
        page = entries[start : start + self.page_size]
        headers = {}
        if start + self.page_size < len(entries):
            q = f"recursive={str(recursive).lower()}&expand=false&cursor={start + self.page_size}"
            sub_q = "/" + quote(sub, safe="") if sub else ""
            nxt = f"{self.url}/api/datasets/{self.repo_id}/tree/{self.commit}{sub_q}?{q}"
            headers["Link"] = f'<{nxt}>; rel="next"'
        self._json(h, method, page, headers)

    def _resolve(self, h: BaseHTTPRequestHandler, method: str, rel: str) -> None:
        f = self.files.get(rel)
        if f is None:
            self._error(h, method, 404, "EntryNotFound", f"{rel} does not exist on {self.commit}")
            return
        common = {"X-Repo-Commit": self.commit}
        if f.sha256 is not None:
            self._send(h, method, 302, b"", {**common, "Location": f"{self.cdn_url}/cdn/{f.sha256}/{quote(f.path)}",
                                              "X-Linked-Etag": f'"{f.sha256}"',
                                              "X-Linked-Size": str(len(f.data))})  # fmt: skip
            return
        if method == "GET" and not self._body_allowed(h, method):
            return
        self._send(
            h,
            method,
            200,
            f.data,
            {**common, "ETag": f'"{f.oid}"', "Content-Type": "application/octet-stream"},
        )

    def _body_allowed(self, h: BaseHTTPRequestHandler, method: str) -> bool:
        with self._lock:
            if self.fail_after_bodies is not None and self.bodies_served >= self.fail_after_bodies:
                fail = True
            else:
                fail = False
                self.bodies_served += 1
        if fail:
            self._error(h, method, 500, "InternalError", "stand-in hub: injected failure")
        return not fail

    def _cdn(self, h: BaseHTTPRequestHandler, method: str, sha: str) -> None:
        f = self.by_sha.get(sha.split("/")[0])
        if f is None:
            self._error(h, method, 404, "EntryNotFound", "no such blob")
            return
        if method == "GET" and not self._body_allowed(h, method):
            return
        data = f.data
        rng = h.headers.get("Range")
        if rng and rng.startswith("bytes="):
            a_s, _, b_s = rng[6:].partition("-")
            a = int(a_s)
            b = int(b_s) if b_s else len(data) - 1
            part = data[a : b + 1]
            self._send(
                h,
                method,
                206,
                part,
                {"Content-Range": f"bytes {a}-{b}/{len(data)}", "ETag": f'"{sha}"'},
            )
            return
        self._send(
            h, method, 200, data, {"ETag": f'"{sha}"', "Content-Type": "application/octet-stream"}
        )
