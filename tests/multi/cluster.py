"""A lecture deployment on loopback for the tests and the benchmark: PostgreSQL (the test
server), ``lecture serve`` processes, ``lecture grade-worker`` processes and HAProxy running the
configuration printed in docs/deploy.md (its ports and certificate swapped for throwaway ones)."""
from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import ssl
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[2]
DEPLOY_DOC = ROOT / "docs" / "deploy.md"
TOKEN = "instructor-token-of-the-cluster-test"
HAPROXY = shutil.which("haproxy") or "/usr/sbin/haproxy"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def haproxy_config(app_ports: dict[str, int], http: int, https: int, pem: Path) -> str:
    """docs/deploy.md's HAProxy configuration, bound to loopback test ports."""
    text = DEPLOY_DOC.read_text(encoding="utf-8")
    found = re.search(r"```haproxy\n(.*?)```", text, re.S)
    assert found, "docs/deploy.md has no ```haproxy block"
    cfg = found.group(1)
    cfg = cfg.replace("bind :80\n", f"bind 127.0.0.1:{http}\n")
    cfg = cfg.replace("bind :443 ssl crt /etc/haproxy/lecture.pem",
                      f"bind 127.0.0.1:{https} ssl crt {pem}")
    for node, default in (("app1", 8001), ("app2", 8002)):
        cfg = cfg.replace(f"127.0.0.1:{default}", f"127.0.0.1:{app_ports[node]}")
    assert str(pem) in cfg and str(app_ports["app2"]) in cfg, "the documented config changed shape"
    return cfg


def certificate(where: Path) -> Path:
    key, crt, pem = where / "key.pem", where / "crt.pem", where / "lecture.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1",
                    "-subj", "/CN=localhost", "-addext", "subjectAltName=IP:127.0.0.1,DNS:localhost",
                    "-keyout", str(key), "-out", str(crt)],
                   check=True, capture_output=True)
    pem.write_bytes(crt.read_bytes() + key.read_bytes())
    return pem


def no_verify() -> ssl.SSLContext:
    ctx = ssl.create_default_context()
    ctx.check_hostname = False
    ctx.verify_mode = ssl.CERT_NONE
    return ctx


@dataclass
class Cluster:
    root: Path
    database_url: str
    models_dir: Path
    grading: str = "queue"
    class_mode: bool = True
    viser: bool = True
    app_ports: dict[str, int] = field(default_factory=dict)
    procs: dict[str, subprocess.Popen] = field(default_factory=dict)
    http_port: int = 0
    https_port: int = 0
    token: str = TOKEN

    @property
    def url(self) -> str:
        return f"https://127.0.0.1:{self.https_port}"

    @property
    def ws_url(self) -> str:
        return f"wss://127.0.0.1:{self.https_port}"

    def _log(self, name: str):
        return open(self.root / f"{name}.log", "ab")

    def _env(self) -> dict:
        return dict(os.environ, LECTURE_INSTRUCTOR_TOKEN=self.token, PYTHONUNBUFFERED="1")

    def start_app(self, node: str) -> None:
        data = self.root / node
        data.mkdir(exist_ok=True)
        if not (data / "models").exists():
            (data / "models").symlink_to(self.models_dir, target_is_directory=True)
        port = self.app_ports.setdefault(node, free_port())
        cmd = [sys.executable, "-m", "server.cli", "serve", "--node", node, "--port", str(port),
               "--data-dir", str(data), "--database-url", self.database_url,
               "--grading", self.grading, "--no-train"]
        if self.class_mode:
            cmd.append("--class-mode")
        if not self.viser:
            cmd.append("--no-viser")
        if "--forwarded-allow-ips" in _serve_help():
            cmd += ["--forwarded-allow-ips", "127.0.0.1"]
        self.procs[node] = subprocess.Popen(cmd, cwd=ROOT, env=self._env(),
                                            stdout=self._log(node), stderr=subprocess.STDOUT)

    def start_worker(self, name: str = "worker", jobs: int = 2, dev_grader: bool = False) -> None:
        cmd = [sys.executable, "-m", "server.cli", "grade-worker", "--database-url",
               self.database_url, "--jobs", str(jobs), "--name", f"{name}-{time.time_ns()}"]
        if dev_grader:
            cmd.append("--dev-grader")
        self.procs[name] = subprocess.Popen(cmd, cwd=ROOT, env=self._env(),
                                            stdout=self._log(name), stderr=subprocess.STDOUT)

    def start_balancer(self) -> None:
        pem = certificate(self.root)
        self.http_port, self.https_port = free_port(), free_port()
        cfg = self.root / "haproxy.cfg"
        cfg.write_text(haproxy_config(self.app_ports, self.http_port, self.https_port, pem))
        check = subprocess.run([HAPROXY, "-c", "-f", str(cfg)], capture_output=True, text=True)
        assert check.returncode == 0, check.stdout + check.stderr
        self.procs["haproxy"] = subprocess.Popen([HAPROXY, "-db", "-f", str(cfg)],
                                                 stdout=self._log("haproxy"),
                                                 stderr=subprocess.STDOUT)

    def kill(self, name: str) -> None:
        proc = self.procs.pop(name)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)

    def wait_app(self, node: str, timeout: float = 120) -> None:
        self._wait(f"http://127.0.0.1:{self.app_ports[node]}/healthz", node, timeout)

    def wait_worker(self, timeout: float = 60) -> None:
        """Until a worker's heartbeat is in the database."""
        from sqlalchemy import create_engine, text
        engine = create_engine(self.database_url)
        deadline = time.monotonic() + timeout
        try:
            while time.monotonic() < deadline:
                self._alive("worker")
                with engine.connect() as conn:
                    n = conn.execute(text("SELECT count(*) FROM server_nodes WHERE kind = "
                                          "'worker' AND seen_at > :t"),
                                     {"t": time.time() - 5}).scalar()
                if n:
                    return
                time.sleep(0.2)
        finally:
            engine.dispose()
        raise AssertionError(f"no grade worker came up; see {self.root / 'worker.log'}")

    def wait_balanced(self, timeout: float = 30) -> None:
        """Until HAProxy answers and both servers pass its health check."""
        deadline = time.monotonic() + timeout
        with httpx.Client(verify=False, timeout=5) as c:
            while time.monotonic() < deadline:
                try:
                    seen = {c.get(f"{self.url}/healthz").status_code for _ in range(4)}
                    if seen == {200}:
                        return
                except httpx.HTTPError:
                    pass
                time.sleep(0.2)
        raise AssertionError(f"the balancer did not come up; see {self.root / 'haproxy.log'}")

    def _alive(self, name: str) -> None:
        proc = self.procs.get(name)
        if proc is not None and proc.poll() is not None:
            log = (self.root / f"{name}.log").read_text(errors="replace")[-3000:]
            raise AssertionError(f"{name} exited with {proc.returncode}:\n{log}")

    def _wait(self, url: str, name: str, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self._alive(name)
            try:
                if httpx.get(url, timeout=2).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.25)
        raise AssertionError(f"{name} did not answer {url} within {timeout} s")

    def stop(self) -> None:
        for _name, proc in list(self.procs.items()):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for _name, proc in list(self.procs.items()):
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
        self.procs.clear()


_HELP: str | None = None


def _serve_help() -> str:
    global _HELP
    if _HELP is None:
        _HELP = subprocess.run([sys.executable, "-m", "server.cli", "serve", "--help"], cwd=ROOT,
                               capture_output=True, text=True).stdout
    return _HELP
