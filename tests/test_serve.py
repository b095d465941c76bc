"""`mambaplace serve`: the JSON API through Starlette's TestClient (schema, the CLI's numbers,
every refusal, a failure inside the model, concurrent requests), the real server as a
subprocess (loopback, SIGTERM), and the page in headless Chromium (marked ``browser``).

One tiny work dir is trained once per module (coarse + fine, 2 steps each); the subprocess
server is started once and shared by the tests that need a real socket.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
from pathlib import Path
from urllib.request import Request, urlopen

import pytest

pytest.importorskip("starlette")
pytest.importorskip("httpx")  # Starlette's TestClient

from starlette.testclient import TestClient  # noqa: E402

from benchmarks import serve as browser  # noqa: E402  (the Chromium and server helpers)
from conftest import XLA_TWO_DEVICE_FLAGS  # noqa: E402
from mambaplace_jax import cli  # noqa: E402
from mambaplace_jax import config as cfg  # noqa: E402
from mambaplace_jax.eval.localize import Localizer  # noqa: E402
from mambaplace_jax.serve import app as serve_app  # noqa: E402
from mambaplace_jax.serve import service as sv  # noqa: E402
from mambaplace_jax.train import loop  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
TEXTS = ["The pose is north of a gray pole. The pose is east of a dark-green vegetation.",
         "The pose is west of a beige building. The pose is south of a gray road. "
         "The pose is on-top of a green terrain.",
         "  The pose is east of a black pole.\n\nThe pose is north of a zorblax.  "]
TOP_K = 3


@pytest.fixture(scope="module")
def workdir(tiny_city, tmp_path_factory):
    """A tiny coarse + fine work dir, 2 training steps each."""
    c = cfg.load_config_file(str(REPO / "configs/tiny.py"))
    c.data.dir, c.data.prefetch, c.train.max_steps = str(tiny_city), 0, 2
    w = tmp_path_factory.mktemp("serve") / "w"
    for stage in ("coarse", "fine"):
        loop.train_and_evaluate(c, str(w), stage, log=lambda m: None)
    return w


@pytest.fixture(scope="module")
def service(workdir, tiny_city):
    loc = Localizer.from_workdir(workdir)
    loc.index(tiny_city, "test")
    s = sv.Service(loc, name="tiny", top_k=TOP_K, log=lambda m: None)
    s.warm_up()
    return s


@pytest.fixture(scope="module")
def client(service):
    with TestClient(serve_app.create_app(service), raise_server_exceptions=False) as c:
        yield c


def _error(r, status):
    """The body of a JSON error of ``status``: one line, no traceback."""
    assert r.status_code == status, (r.status_code, r.text)
    assert r.headers["content-type"] == "application/json"
    body = r.json()
    assert set(body) == {"error"} and isinstance(body["error"], str) and body["error"]
    assert "\n" not in body["error"] and "Traceback" not in r.text
    return body["error"]


# ----------------------------------------------------------------------------- the answers

def test_localize_equals_the_cli_json(client, workdir, tiny_city, capsys):
    for text, k in ((TEXTS[0], TOP_K), (TEXTS[2], 2)):
        r = client.post("/api/localize", json={"text": text, "top_k": k})
        assert r.status_code == 200, r.text
        rc = cli.main(["localize", text, "--workdir", str(workdir), "--map", str(tiny_city),
                       "--top-k", str(k), "--json"])
        out = capsys.readouterr().out
        assert rc == 0
        assert r.text + "\n" == out  # the same bytes, so the same numbers
        assert r.json() == json.loads(out)


def test_localize_schema_and_headers(client, service):
    r = client.post("/api/localize", json={"text": TEXTS[2]})
    body = r.json()
    assert r.status_code == 200 and r.headers["content-type"] == "application/json"
    assert set(body) == {"query", "hints", "position", "results"}
    assert body["query"] == TEXTS[2] and len(body["hints"]) == 6 and body["position"] == "fine"
    assert [x["rank"] for x in body["results"]] == list(range(1, TOP_K + 1))  # the default
    cells = {(service.data.scene_names[s], str(c))
             for s, c in zip(service.data.cell_scene, service.data.cell_id)}
    for x in body["results"]:
        assert set(x) == {"rank", "scene", "cell_id", "score", "x", "y"}
        assert (x["scene"], x["cell_id"]) in cells
        assert all(isinstance(x[f], float) for f in ("score", "x", "y"))
    scores = [x["score"] for x in body["results"]]
    assert scores == sorted(scores, reverse=True)
    assert r.headers["server-timing"].startswith("model;dur=")
    warnings = json.loads(r.headers["x-localize-warnings"])
    assert any("zorblax" in w for w in warnings) and any("cyclically" in w for w in warnings)
    assert "x-localize-warnings" not in client.post(
        "/api/localize", json={"text": " ".join(body["hints"][:1] * 6)}).headers


def test_map_queries_and_health(client, service):
    data = service.data
    m = client.get("/api/map").json()
    assert m["split"] == "test" and m["scenes"] == list(data.scene_names)
    assert m["num_cells"] == data.num_cells == len(m["cells"]["cell_id"])
    assert m["cells"]["bbox"][0] == pytest.approx(list(data.cell_bbox_w[0, [0, 1, 3, 4]]),
                                                  abs=0.01)
    assert m["objects_included"] and m["num_poses"] == data.num_poses
    o = m["objects"]
    assert 0 < len(o["x"]) <= data.num_objects
    assert all(c.startswith("#") and len(c) == 7 for c in o["color"])
    assert {m["classes"][i] for i in o["label"]} <= set(m["classes"])
    want = set()  # (scene, class, x, y) of every object of every cell, in world metres
    for i in range(data.num_objects):
        c = data.obj_cell[i]
        x, y = data.cell_bbox_w[c, :2] + data.obj_center[i, :2] * data.cell_size[c]
        want.add((int(data.obj_scene[i]), int(data.obj_label[i]), round(x, 1), round(y, 1)))
    got = set(zip(o["scene"], o["label"], o["x"], o["y"]))
    assert len(got) == len(o["x"]) and got == want  # each object once

    bounded = sv.map_payload(data, name="tiny", max_cells=data.num_cells - 1)
    assert not bounded["objects_included"] and bounded["objects"] is None
    assert str(data.num_cells - 1) in bounded["note"]
    assert len(bounded["cells"]["cell_id"]) == data.num_cells

    q = client.get("/api/queries?n=4").json()
    assert q["split"] == "test" and len(q["queries"]) == 4
    for x in q["queries"]:
        p = x["pose_index"]
        assert x["text"] == data.description(p)
        assert (x["x"], x["y"]) == (data.pose_w[p, 0], data.pose_w[p, 1])
        assert x["cell_id"] == data.cell_id[data.pose_cell[p]]
    assert len(client.get("/api/queries").json()["queries"]) == 1

    h = client.get("/healthz").json()
    assert h["status"] == "ok" and h["num_cells"] == data.num_cells and h["top_k"] == TOP_K
    assert h["limits"] == {"max_body_bytes": 65536, "max_text_chars": sv.MAX_TEXT_CHARS,
                           "max_top_k": min(sv.MAX_TOP_K, data.num_cells),
                           "max_queries": sv.MAX_QUERIES}


def test_the_page_is_ours_and_names_no_other_host(client):
    page = client.get("/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert "default-src 'self'" in page.headers["content-security-policy"]
    for path in ("/static/app.js", "/static/style.css"):
        r = client.get(path)
        assert r.status_code == 200 and r.content
        assert "http://" not in r.text.replace("http://www.w3.org/2000/svg", "")
        assert "https://" not in r.text
    assert "https://" not in page.text and 'src="/static/app.js"' in page.text


# ----------------------------------------------------------------------------- refusals

@pytest.mark.parametrize("body,status,words", [
    ({"text": "x" * (sv.MAX_TEXT_CHARS + 1)}, 422, "more than"),
    ({"text": "The pose is north of a gray pole.", "top_k": True}, 422, "integer"),
    ({"text": "The pose is north of a gray pole.", "top_k": 2.0}, 422, "integer"),
    ({"text": "The pose is north of a gray pole.", "top_k": "3"}, 422, "integer"),
    ({"text": "The pose is north of a gray pole.", "top_k": None}, 422, "integer"),
    ({"text": "The pose is north of a gray pole.", "top_k": 0}, 422, "1.."),
    ({"text": "The pose is north of a gray pole.", "top_k": -2}, 422, "1.."),
    ({"text": "The pose is north of a gray pole.", "top_k": 10 ** 30}, 422, "1.."),
    ({"text": 5}, 422, "string"),
    ({}, 422, "string"),
    ({"text": "   \n "}, 422, "empty"),
    ({"text": "a", "top-k": 3}, 422, "unknown field"),
    ([1, 2], 422, "JSON object"),
    ("The pose is north of a gray pole.", 422, "JSON object"),
])
def test_bad_fields_are_422(client, body, status, words):
    assert words in _error(client.post("/api/localize", json=body), status)


def test_top_k_is_bounded_by_the_map(client, service):
    n = service.max_top_k
    assert n == min(sv.MAX_TOP_K, service.data.num_cells)
    assert f"1..{n}" in _error(client.post("/api/localize", json={"text": TEXTS[0],
                                                                   "top_k": n + 1}), 422)
    with pytest.raises(sv.UserError, match="--top-k"):
        sv.Service(service.localizer, name="x", top_k=n + 1)


@pytest.mark.parametrize("raw", [b"{bad", b"", b"\xff\xfe\x00", b"[" * 60_000,
                                 b'{"text": "\\ud800"}'])
def test_malformed_bodies(client, raw):
    r = client.post("/api/localize", content=raw[:sv.MAX_BODY_BYTES],
                    headers={"content-type": "application/json"})
    if raw.startswith(b'{"text"'):
        assert "Unicode" in _error(r, 422)
    else:
        assert "not JSON" in _error(r, 400)


def test_bodies_over_64_kib_are_413(client):
    big = json.dumps({"text": "a" * sv.MAX_BODY_BYTES})
    assert "65536" in _error(client.post("/api/localize", content=big), 413)

    def chunks():  # no Content-Length: the stream is counted
        for _ in range(80):
            yield b"x" * 1024

    assert "65536" in _error(client.post("/api/localize", content=chunks()), 413)
    exactly = json.dumps({"text": "The pose is north of a gray pole."}).encode()
    exactly = exactly[:-1] + b" " * (sv.MAX_BODY_BYTES - len(exactly)) + b"}"
    assert client.post("/api/localize", content=exactly).status_code == 200


@pytest.mark.parametrize("method,path,status", [
    ("GET", "/nope", 404), ("GET", "/api/localize", 405), ("POST", "/api/map", 405),
    ("GET", "/static/../../../etc/passwd", 404), ("GET", "/static/index.html", 404),
    ("GET", "/api/queries?n=0", 422), ("GET", "/api/queries?n=101", 422),
    ("GET", "/api/queries?n=1.5", 422), ("GET", "/api/queries?n=../x", 422),
    ("DELETE", "/healthz", 405)])
def test_unknown_routes_and_bad_parameters(client, method, path, status):
    _error(client.request(method, path), status)


def test_only_loopback_host_names_when_bound_to_loopback(service):
    app = serve_app.create_app(service, allowed_hosts=serve_app.LOOPBACK_NAMES)
    with TestClient(app, base_url="http://127.0.0.1:8000") as c:
        assert c.get("/healthz").status_code == 200
        assert c.get("/healthz", headers={"host": "localhost:8000"}).status_code == 200
        assert "answers for" in _error(c.get("/healthz", headers={"host": "evil.example"}), 421)
    assert serve_app.is_loopback("127.0.0.1") and serve_app.is_loopback("::1")
    assert serve_app.is_loopback("localhost") and not serve_app.is_loopback("0.0.0.0")


def test_a_failure_inside_the_model_is_a_json_500_and_the_server_goes_on(client, service,
                                                                         monkeypatch):
    logged = []
    monkeypatch.setattr(service, "log", logged.append)

    def broken(text, top_k):
        raise RuntimeError("boom in the model")

    monkeypatch.setattr(service.localizer, "localize", broken)
    msg = _error(client.post("/api/localize", json={"text": TEXTS[0]}), 500)
    assert "RuntimeError" in msg and "boom" not in msg  # the details stay in the server's log
    assert "boom in the model" in logged[0] and "Traceback" in logged[0]
    monkeypatch.undo()
    assert client.post("/api/localize", json={"text": TEXTS[0]}).status_code == 200


def test_concurrent_requests_give_the_serial_answers(client, service, monkeypatch):
    jobs = [(t, k) for t in TEXTS for k in (1, TOP_K)] * 4
    serial = {(t, k): client.post("/api/localize", json={"text": t, "top_k": k}).json()
              for t, k in set(jobs)}
    inside, most, lock = [0], [0], threading.Lock()
    real = service.localizer.localize

    def counted(text, top_k):  # how many requests are in the model at once
        with lock:
            inside[0] += 1
            most[0] = max(most[0], inside[0])
        try:
            return real(text, top_k)
        finally:
            with lock:
                inside[0] -= 1

    monkeypatch.setattr(service.localizer, "localize", counted)
    got, errors = [], []

    def worker(i):
        try:
            for t, k in jobs[i::8]:
                r = client.post("/api/localize", json={"text": t, "top_k": k})
                got.append(((t, k), r.status_code, r.json()))
        except Exception as e:  # noqa: BLE001 (reported below)
            errors.append(e)

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len(got) == len(jobs)
    for key, status, body in got:
        assert status == 200 and body == serial[key]
    assert 1 <= most[0] <= sv.MODEL_WORKERS  # a bounded number in the model at once


def test_concurrent_requests_get_their_own_warnings(client):
    words = [f"zorb{chr(97 + i)}" for i in range(8)]
    got = {}

    def worker(word):
        for _ in range(3):
            r = client.post("/api/localize", json={"text": f"The pose is north of a {word}."})
            got.setdefault(word, []).append(json.loads(r.headers["x-localize-warnings"]))

    threads = [threading.Thread(target=worker, args=(w,)) for w in words]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for word, answers in got.items():
        for warnings in answers:
            text = " ".join(warnings)
            assert word in text and not any(w in text for w in words if w != word)


# ----------------------------------------------------------------------------- the command

def test_serve_without_the_library_is_one_line(workdir, tiny_city, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "starlette", None)
    rc = cli.main(["serve", "--workdir", str(workdir), "--map", str(tiny_city)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1
    assert 'pip install -e ".[serve]"' in err and err.startswith("mambaplace serve: error: ")


def test_a_port_in_use_is_one_line_before_loading(workdir, tiny_city, capsys):
    import socket

    handlers = [signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)]
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        rc = cli.main(["serve", "--workdir", str(workdir / "missing"), "--map", str(tiny_city),
                       "--port", str(s.getsockname()[1])])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "cannot listen on 127.0.0.1 port" in err and len(err.splitlines()) == 1
    rc = cli.main(["serve", "--workdir", str(workdir), "--map", str(tiny_city), "--port", "70000"])
    assert rc == 2 and "0..65535" in capsys.readouterr().err
    # the refusals leave this process's signal handlers as they were
    assert [signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)] == handlers


def test_other_hosts_are_warned_about(service, monkeypatch):
    logged = []
    monkeypatch.setattr(service, "log", logged.append)
    monkeypatch.setattr("uvicorn.Server.run", lambda self, sockets: None)

    class Sock:  # what serve() reads of a socket bound to every interface
        def getsockname(self):
            return ("0.0.0.0", 8000)

        def listen(self, backlog):
            pass

    assert serve_app.serve(service, Sock()) == 0
    assert "no authentication" in logged[0]


def test_importing_the_package_does_not_import_the_server_library():
    code = ("import sys, mambaplace_jax, mambaplace_jax.cli, mambaplace_jax.serve; "
            "mambaplace_jax.cli.build_parser(); "
            "print(sorted(m for m in ('starlette', 'uvicorn', 'jax') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO,
                         check=True).stdout
    assert out.strip() == "[]"


def test_the_page_ships_as_package_data():
    import tomllib

    data = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    patterns = data["package-data"]["mambaplace_jax.serve"]
    static = REPO / "mambaplace_jax/serve/static"
    shipped = {p.name for pat in patterns for p in (static.parent).glob(pat)}
    assert {name for name, _ in serve_app.STATIC.values()} <= shipped


# ----------------------------------------------------------------------------- the real server

@pytest.fixture(scope="module")
def server(workdir, tiny_city):
    """``mambaplace serve --port 0`` as a subprocess: (process, URL); stopped at the end."""
    env = dict(os.environ, XLA_FLAGS=XLA_TWO_DEVICE_FLAGS)  # as this process: the same numbers
    proc, url = browser.start_server(workdir, tiny_city, top_k=TOP_K, env=env)
    yield proc, url
    if proc.poll() is None:
        browser.stop_server(proc)


def _get(url):
    with urlopen(url, timeout=30) as r:
        return json.loads(r.read())


def test_the_real_server_over_loopback(server, client):
    _, url = server
    assert url.startswith("http://127.0.0.1:")
    assert _get(url + "healthz")["status"] == "ok"
    status, body, headers = browser.post_json(url, "/api/localize", {"text": TEXTS[0]})
    assert status == 200 and body == client.post("/api/localize", json={"text": TEXTS[0]}).json()
    req = Request(url + "api/localize", data=b"x" * (sv.MAX_BODY_BYTES + 1), method="POST")
    with pytest.raises(Exception) as e:  # urllib raises HTTPError for 4xx
        urlopen(req, timeout=30)
    assert e.value.code == 413 and "65536" in json.loads(e.value.read())["error"]


@pytest.mark.browser
def test_the_page_in_headless_chromium(server, tmp_path):
    reason = browser.missing_browser()
    if reason and os.environ.get("CI") == "true":  # .ci/run installs it: CI must run this test
        pytest.fail(reason)
    if reason:
        pytest.skip(reason)
    _, url = server
    driver = browser.chromium(tmp_path / "profile")
    try:
        driver.get(url)
        assert browser.wait_for_state(driver, ("ready", "error")) == "ready"
        cells = driver.find_elements("css selector", "#cells rect.cell")
        assert len(cells) == _get(url + "healthz")["num_cells"]
        assert driver.find_elements("css selector", "#objects circle")
        assert browser.random_query(driver) == "done"
        text = driver.find_element("id", "query").get_attribute("value")
        _, want, _ = browser.post_json(url, "/api/localize", {"text": text})
        rows = driver.find_elements("css selector", "#results tbody tr")
        assert [r.find_elements("tag name", "td")[1].text for r in rows] == \
            [x["cell_id"] for x in want["results"]]
        assert len(driver.find_elements("css selector", "#ranked rect.ranked")) == TOP_K
        marks = driver.find_elements("css selector", "#markers circle.candidate")
        assert sorted((float(m.get_attribute("data-x")), float(m.get_attribute("data-y")))
                      for m in marks) == sorted((x["x"], x["y"]) for x in want["results"])
        box = driver.find_element("id", "map").rect
        scenes = [x["scene"] for x in want["results"]]  # the view fits the scene with the most
        focus = max(dict.fromkeys(scenes), key=scenes.count)  # (ties: the better rank)
        for m in marks + driver.find_elements("css selector", "#markers circle.truth"):
            if m.get_attribute("data-scene") != focus:
                continue
            r = m.rect  # drawn inside the map's view
            assert box["x"] <= r["x"] <= box["x"] + box["width"]
            assert box["y"] <= r["y"] <= box["y"] + box["height"]
        assert len(driver.find_elements("css selector", "#markers circle.truth")) == 1
        assert "true pose" in driver.find_element("id", "truth").text
        assert " ms" in driver.find_element("id", "status").text
        driver.save_screenshot(str(tmp_path / "serve.png"))
        assert (tmp_path / "serve.png").stat().st_size > 10_000
        errors = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
        assert not errors, errors
    finally:
        driver.quit()


def test_sigterm_stops_the_server_cleanly(server):
    proc, _ = server
    rc, err = browser.stop_server(proc, signal.SIGTERM)
    assert rc == 0 and "Traceback" not in err, err
    assert "stopped (SIGTERM)" in err
