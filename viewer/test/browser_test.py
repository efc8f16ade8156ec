"""The viewer in a real browser (headless Chromium, WebGL through SwiftShader), against a live
`geogs serve --http same --api-key KEY` started by tests/integration/viewer.rs:

  - a wrong or missing key gets the page's own message;
  - a finished session opens, and the view set to keyframe k's pose and intrinsics (1:1 pixels,
    trajectory hidden) matches the server's own `/render` of keyframe k (PSNR >= 20 dB);
  - during a live session the viewer's Gaussian count grows after keyframes;
  - no secret appears in any URL the page requested (the browser's request log) and the page
    logged no error (a Content-Security-Policy refusal among them).

    GEOGS_TEST_URL=http://127.0.0.1:PORT GEOGS_TEST_KEY=KEY GEOGS_TEST_SAMPLE=DIR \
    GEOGS_CHROMIUM=/usr/bin/chromium python browser_test.py [OUT_DIR]
"""

import base64
import io
import os
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
from PIL import Image
from playwright.sync_api import sync_playwright

from geogs_client import Client, read_folder

KEYFRAME = 1
PSNR_BAR = 20.0


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float(10 * np.log10(255.0**2 / max(mse, 1e-12)))


def rest_png(url: str, secret: str) -> np.ndarray:
    req = urllib.request.Request(url, headers={"Authorization": f"Bearer {secret}", "Accept": "image/png"})
    with urllib.request.urlopen(req, timeout=120) as r:
        return np.asarray(Image.open(io.BytesIO(r.read())).convert("RGB"))


def wait_for(page, expr: str, what: str, timeout_s: float = 120.0):
    """Polls `expr` with `page.evaluate` (the page's CSP forbids the string evaluation that
    Playwright's `wait_for_function` does inside the page)."""
    deadline = time.time() + timeout_s
    while not page.evaluate(expr):
        if time.time() > deadline:
            body = page.evaluate("JSON.stringify(document.body.dataset)")
            msg = page.text_content("#message")
            raise AssertionError(f"{what}: not within {timeout_s} s (page: {body}, message: {msg!r})")
        page.wait_for_timeout(200)


def use_secret(page, secret: str):
    page.fill("#secret", secret)
    page.click("#auth button")


def main():
    url = os.environ["GEOGS_TEST_URL"].rstrip("/")
    key = os.environ["GEOGS_TEST_KEY"]
    sample = Path(os.environ["GEOGS_TEST_SAMPLE"])
    chromium = os.environ.get("GEOGS_CHROMIUM", "/usr/bin/chromium")
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else None

    client = Client(url, api_key=key)
    _, frames = read_folder(sample, limit=24)
    finished = client.create_session(name="viewer: finished")
    for _ in finished.stream(frames[:10], window=4):
        pass
    finished.close()
    n_keyframes = len(finished.trajectory(keyframes=True))
    assert n_keyframes > KEYFRAME, f"the finished session has {n_keyframes} keyframes"

    requests, problems = [], []
    with sync_playwright() as p:
        browser = p.chromium.launch(
            executable_path=chromium,
            args=["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-sandbox", "--disable-gpu-sandbox"],
        )
        ctx = browser.new_context(viewport={"width": 1100, "height": 700}, device_scale_factor=1)
        ctx.on("request", lambda r: requests.append(r.url))
        page = ctx.new_page()
        # The refusals the test provokes are logged by the browser as failed loads; anything
        # else logged as an error (a script error, a Content-Security-Policy refusal) fails.
        expected = "Failed to load resource: the server responded with a status of 40"
        page.on("console", lambda m: m.type == "error" and not m.text.startswith(expected) and problems.append(m.text))
        page.on("pageerror", lambda e: problems.append(str(e)))

        # No key: the server needs one to list sessions, and the page says so.
        page.goto(f"{url}/viewer/")
        wait_for(page, "document.body.dataset.message === 'error'", "the page's message without a key")
        assert "API key" in page.text_content("#message"), page.text_content("#message")
        # A wrong key opens nothing, said in the page's words.
        use_secret(page, "not-the-key")
        page.fill("#session-id", finished.id)
        page.click("#open button")
        wait_for(page, "document.body.dataset.state === 'refused'", "a wrong key refused")
        message = page.text_content("#message")
        assert "does not open this session" in message, message

        # The right key: the session is listed, opens, and its map is drawn.
        use_secret(page, key)
        page.wait_for_selector(f"#sessions li[data-session='{finished.id}']")
        page.click(f"#sessions li[data-session='{finished.id}']")
        wait_for(page, "document.body.dataset.state === 'finished' && Number(document.body.dataset.gaussians) > 0",
                 "the finished session's map")
        drawn = int(page.evaluate("document.body.dataset.gaussians"))
        assert drawn == finished.info()["gaussians"], (drawn, finished.info()["gaussians"])

        # Keyframe k's camera, one canvas pixel per image pixel, without the trajectory's lines.
        page.uncheck("#show-trajectory")
        page.check("#exact")
        page.fill("#keyframe", str(KEYFRAME))
        page.click("#view-keyframe")
        wait_for(page, f"document.body.dataset.keyframeView === '{KEYFRAME}' && "
                       "Number(document.body.dataset.stillMs) > 1500", "a settled keyframe view")
        # The canvas's own pixels (its drawing buffer is kept): an element screenshot would
        # resample it at the page's fractional layout offsets.
        data_url = page.evaluate("document.getElementById('view').toDataURL('image/png')")
        shot = np.asarray(Image.open(io.BytesIO(base64.b64decode(data_url.split(",", 1)[1]))).convert("RGB"))
        server = rest_png(f"{url}/v1/sessions/{finished.id}/render?keyframe={KEYFRAME}", finished.token)
        assert shot.shape == server.shape, (shot.shape, server.shape)
        score = psnr(shot, server)
        if out:
            out.mkdir(parents=True, exist_ok=True)
            Image.fromarray(shot).save(out / "viewer.png")
            Image.fromarray(server).save(out / "render.png")
            page.uncheck("#exact")
            page.check("#show-trajectory")
            page.wait_for_timeout(1500)
            page.screenshot(path=str(out / "page.png"))
        print(f"viewer vs /render, keyframe {KEYFRAME}: {score:.2f} dB PSNR")
        assert score >= PSNR_BAR, f"viewer vs /render: {score:.2f} dB < {PSNR_BAR}"

        # A live session, opened by its token alone: the drawn map grows after keyframes.
        live = client.create_session(name="viewer: live")
        first = live.stream(frames[:2], window=2)
        for _ in first:
            pass
        # A new tab: no key kept (the page keeps it per tab); the token alone opens the session.
        page.close()
        page = ctx.new_page()
        page.on("console", lambda m: m.type == "error" and not m.text.startswith(expected) and problems.append(m.text))
        page.on("pageerror", lambda e: problems.append(str(e)))
        page.goto(f"{url}/viewer/#session={live.id}")
        wait_for(page, "document.body.dataset.state === 'refused'", "a session without a key refused")
        use_secret(page, live.token)
        wait_for(page, "document.body.dataset.state === 'live' && Number(document.body.dataset.gaussians) > 0",
                 "the live session's first map")
        counts = [int(page.evaluate("document.body.dataset.gaussians"))]
        done = threading.Event()

        def rest_of_stream():
            try:
                for _ in live.stream(frames[2:], window=2, first_sequence=2):
                    pass
            finally:
                done.set()

        t = threading.Thread(target=rest_of_stream)
        t.start()
        deadline = time.time() + 300
        while time.time() < deadline and not (done.is_set() and counts[-1] > counts[0]):
            page.wait_for_timeout(500)
            c = int(page.evaluate("document.body.dataset.gaussians"))
            if c != counts[-1]:
                counts.append(c)
        t.join()
        print(f"live session: the viewer drew {counts} Gaussians as keyframes landed")
        assert counts[-1] > counts[0], f"the drawn map did not grow: {counts}"
        live.close()
        browser.close()

    secrets = [key, finished.token, live.token]
    leaked = [u for u in requests if any(s in u for s in secrets)]
    assert not leaked, f"secrets in request URLs: {leaked}"
    assert any("/map.ply" in u for u in requests), "the page fetched the map"
    assert not problems, f"the page logged errors: {problems}"
    print(f"viewer: ok ({len(requests)} requests, none with a secret in its URL)")


if __name__ == "__main__":
    main()
