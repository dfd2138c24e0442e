"""A ``dyntex preview`` process for the tests and the bench: started on a scene, its first line read
from the pipe, plain HTTP requests by urllib, stopped by a signal; and headless Chromium driven by
Selenium. Nothing here chooses the OpenCL device (the tests' conftest pins it; the bench does not)."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

CHROMEDRIVER = shutil.which("chromedriver")
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
URL_LINE = re.compile(r"preview: (http://127\.0\.0\.1:(\d+))/\?token=([A-Za-z0-9_-]+)$")


class PreviewProcess:
    def __init__(self, scene=None, *extra, env=None, timeout=240):
        args = [sys.executable, "-m", "dyntex_cl", "preview"] + ([str(scene)] if scene is not None else [])
        self.stderr_path = Path(os.environ.get("TMPDIR", "/tmp")) / f"dyntex-preview-test-{os.getpid()}-{id(self)}.err"
        self._err = open(self.stderr_path, "w+b")
        full_env = dict(os.environ, **(env or {}))
        self.proc = subprocess.Popen(args + ["--no-open", *extra], stdout=subprocess.PIPE, stderr=self._err,
                                     env=full_env)
        line = []
        reader = threading.Thread(target=lambda: line.append(self.proc.stdout.readline().decode()), daemon=True)
        reader.start()
        reader.join(timeout)
        self.first_line = line[0].rstrip("\n") if line else ""
        m = URL_LINE.match(self.first_line)
        if not m:
            self.stop()
            raise AssertionError(f"first line {self.first_line!r}; stderr: {self.stderr_text()}")
        self.base, self.port, self.token = m.group(1), int(m.group(2)), m.group(3)
        threading.Thread(target=self.proc.stdout.read, daemon=True).start()   # drain the rest

    def stderr_text(self) -> str:
        self._err.flush()
        return self.stderr_path.read_text(errors="replace")

    def request(self, method, path, body=None, *, token=True, headers=None, raw=None, timeout=120):
        """(status, headers, body bytes) of one request; ``token``: True (header), "query", False or a string."""
        url = self.base + path
        hdrs = dict(headers or {})
        if token is True:
            hdrs["X-Dyntex-Token"] = self.token
        elif token == "query":
            url += ("&" if "?" in url else "?") + f"token={self.token}"
        elif isinstance(token, str):
            hdrs["X-Dyntex-Token"] = token
        data = raw if raw is not None else (json.dumps(body).encode() if body is not None else None)
        if data is not None:
            hdrs.setdefault("Content-Type", "application/json")
        req = urllib.request.Request(url, data=data, method=method, headers=hdrs)
        try:
            with urllib.request.urlopen(req, timeout=timeout) as r:
                return r.status, dict(r.headers), r.read()
        except urllib.error.HTTPError as e:
            return e.code, dict(e.headers), e.read()

    def json(self, method, path, body=None, **kw):
        status, _, data = self.request(method, path, body, **kw)
        return status, json.loads(data)

    def stop(self, sig=signal.SIGTERM, timeout=30) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._err.close()
        try:
            self.stderr_path.unlink()
        except OSError:
            pass
        return self.proc.returncode

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()


def new_browser(width=1400, height=1000):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu",
                f"--window-size={width},{height}", "--disable-background-timer-throttling",
                "--disable-renderer-backgrounding"):
        opts.add_argument(arg)
    return webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)


def wait_for(driver, script, timeout=60, what=""):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        value = driver.execute_script(script)
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what or script}")
