"""The human instructor console: its pictures, API robustness rules, recording, evaluation
rule, and an end-to-end drive in a real headless Chromium (Debian's package) driven by
Playwright."""

import glob
import json
import os
import shutil
import threading
import urllib.error
import urllib.request

import numpy as np
import pytest

from cloning.console.imaging import colour_table, data_url, false_colour, png_bytes, range_png
from cloning.console.server import TOKEN_HEADER, make_server
from cloning.console.session import ConsoleConfig
from emu_mjx import ACTION_NAMES, Outcome, TerrainSpec, build_terrain, flat_spec, make_backend
from emu_mjx.sim import RestState
from search.traces import read_traces, table_to_episodes

CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def short_flat(_terrain_id):
    """Flat ground whose far end is 0.7 m past the start: four forward actions reach it."""
    return flat_spec(length=1.0, flat_before=0.3, flat_after=0.3)


def narrow_flat(_terrain_id):
    """A 0.3 m wide corridor: turning and driving soon leaves it."""
    return flat_spec(length=2.0, width=0.3, flat_before=0.3, flat_after=0.3)


class Console:
    """A console server on a free port in a thread, plus a tiny JSON client that sends each
    session's token (as the page does) on requests for that session."""

    def __init__(self, config: ConsoleConfig):
        self.config = config
        self.tokens = {}
        self.srv = make_server(config, 0)
        self.thread = threading.Thread(target=self.srv.serve_forever, daemon=True)
        self.thread.start()
        self.url = f"http://127.0.0.1:{self.srv.server_address[1]}"

    def raw(self, path, data=None, method=None, headers=None):
        parts = path.split("/")
        if headers is None:
            headers = {"Content-Type": "application/json"}
            if len(parts) > 3 and parts[3] in self.tokens:
                headers[TOKEN_HEADER] = self.tokens[parts[3]]
        req = urllib.request.Request(self.url + path, data=data, method=method or ("GET" if data is None else "POST"),
                                     headers=headers)
        try:
            with urllib.request.urlopen(req, timeout=60) as r:
                return r.status, json.loads(r.read())
        except urllib.error.HTTPError as e:
            return e.code, json.loads(e.read())

    def call(self, path, body=None):
        return self.raw(path, None if body is None else json.dumps(body).encode())

    def new(self):
        st, j = self.call("/api/session", {})
        assert st == 200, j
        self.tokens[j["session"]] = j["token"]
        return j

    def step(self, sid, seq, action):
        return self.call(f"/api/session/{sid}/step", {"seq": seq, "action": action})

    def close(self):
        self.srv.shutdown()
        self.srv.server_close()


@pytest.fixture(scope="module")
def console(tmp_path_factory):
    c = Console(ConsoleConfig(out=str(tmp_path_factory.mktemp("console")), seed=1, spec_for=short_flat))
    yield c
    c.close()


@pytest.fixture(scope="module")
def evaluation(tmp_path_factory):
    c = Console(ConsoleConfig(out=str(tmp_path_factory.mktemp("evaluation")), seed=2, evaluation=True,
                              spec_for=short_flat))
    yield c
    c.close()


def only_episode(path):
    tf = read_traces(path)
    (ep,) = table_to_episodes(tf)
    return tf, ep


def no_temp_files(out):
    return not [f for f in glob.glob(os.path.join(out, "**", "*"), recursive=True) if ".tmp" in os.path.basename(f)]


# --------------------------------------------------------------------------------------
# Images
# --------------------------------------------------------------------------------------


def test_png_decodes_to_the_same_pixels_and_false_colour_follows_its_scale():
    import base64
    import io

    from PIL import Image

    rgb = np.random.default_rng(0).integers(0, 256, (7, 5, 3)).astype(np.uint8)
    assert np.array_equal(np.asarray(Image.open(io.BytesIO(png_bytes(rgb))).convert("RGB")), rgb)
    a = np.array([[0.3, 2.0, np.nan], [-1.0, 9.0, 0.64]])  # m: the ends, no return, beyond both ends, 51/255 up
    img = false_colour(a, 0.3, 2.0, "turbo")
    table = colour_table("turbo")
    assert img.shape == (2, 3, 3) and img.dtype == np.uint8
    assert np.array_equal(img[0, 0], table[0]) and np.array_equal(img[0, 1], table[255])
    assert np.array_equal(img[0, 2], [0, 0, 0]) and np.array_equal(img[1, 0], table[0])
    assert np.array_equal(img[1, 1], table[255]) and np.array_equal(img[1, 2], table[51])
    url = range_png(a)
    assert url == data_url(img) and base64.b64decode(url.removeprefix("data:image/png;base64,")) == png_bytes(img)
    with pytest.raises(ValueError, match="H, W, 3"):
        png_bytes(np.zeros((4, 4), np.uint8))


# --------------------------------------------------------------------------------------
# API robustness
# --------------------------------------------------------------------------------------


def test_out_of_order_and_replayed_steps_are_refused(console):
    j = console.new()
    sid = j["session"]
    st, r = console.step(sid, 1, 1)
    assert st == 409 and "out of order" in r["error"] and "next step is seq 0" in r["error"]
    st, r = console.step(sid, 0, "forward")
    assert st == 200 and r["seq"] == 1 and r["last"]["action"] == "forward"
    st, r = console.step(sid, 0, "forward")  # the same request again
    assert st == 409 and "replayed" in r["error"]
    _, ep = only_episode(console.call(f"/api/session/{sid}")[1]["file"])
    assert ep.steps == 1 and ep.status == "incomplete"


def test_malformed_requests_get_clear_4xx(console):
    sid = console.new()["session"]
    path = f"/api/session/{sid}/step"
    cases = [
        (console.raw(path, b"{not json"), 400, "malformed JSON"),
        (console.raw(path, b"[1, 2]"), 400, "JSON object"),
        (console.raw(path, b""), 400, "empty body"),
        (console.call(path, {"action": 1}), 400, "'seq'"),
        (console.call(path, {"seq": True, "action": 1}), 400, "'seq'"),
        (console.call(path, {"seq": 0, "action": 8}), 400, "unknown action 8"),
        (console.call(path, {"seq": 0, "action": "fly"}), 400, "unknown action 'fly'"),
        (console.call(path, {"seq": 0}), 400, "unknown action None"),
        (console.call("/api/session/nosuchsession/step", {"seq": 0, "action": 1}), 404, "unknown session"),
        (console.call(f"/api/session/{sid}/finish", {"seq": 0, "reason": "bored"}), 400, "reason"),
        (console.call("/api/nothing"), 404, "no such API"),
        (console.call("/static/../server.py"), 404, "no such page"),
        (console.raw(path, b"x" * (70 * 1024)), 413, "at most"),
        (console.raw("/api/info", headers={"Host": "evil.example:80"}), 403, "127.0.0.1"),
    ]
    for (st, r), want_status, want_text in cases:
        assert st == want_status and want_text in r["error"], (want_status, want_text, st, r)
    st, r = console.call(f"/api/session/{sid}")
    assert st == 200 and r["seq"] == 0  # nothing above changed the run


def test_busy_session_refuses_a_second_step(console):
    sid = console.new()["session"]
    s = console.srv.console.sessions[sid]
    assert s.lock.acquire(blocking=False)  # as if an action were running
    try:
        st, r = console.step(sid, 0, 1)
        assert st == 409 and "still running" in r["error"]
    finally:
        s.lock.release()
    assert console.step(sid, 0, 1)[0] == 200


def test_two_tabs_get_two_separate_runs(console):
    a, b = console.new(), console.new()
    assert a["session"] != b["session"] and a["terrain_id"] != b["terrain_id"] and a["file"] != b["file"]
    assert console.step(a["session"], 0, 1)[0] == 200
    assert console.call(f"/api/session/{b['session']}")[1]["seq"] == 0
    assert console.step(b["session"], 0, 3)[0] == 200  # b's seq 0 is its own
    assert console.step(a["session"], 1, 1)[0] == 200
    assert only_episode(console.call(f"/api/session/{a['session']}")[1]["file"])[1].action.tolist() == [1, 1]
    assert only_episode(console.call(f"/api/session/{b['session']}")[1]["file"])[1].action.tolist() == [3]


def test_abandoned_run_is_a_valid_partial_file_marked_incomplete(console):
    j = console.new()
    sid = j["session"]
    assert os.path.dirname(j["file"]).endswith("partial")
    assert not os.path.exists(j["file"])  # nothing to record before the first step
    for seq, a in enumerate([1, 3]):
        assert console.step(sid, seq, a)[0] == 200
    # the browser is closed here: nothing more arrives
    tf, ep = only_episode(j["file"])
    assert ep.status == "incomplete" and ep.steps == 2 and ep.action.tolist() == [1, 3]
    assert tf.metadata["complete"] is False and ep.stats["complete"] is False
    assert ep.instructor == "human" and no_temp_files(console.config.out)


def test_solved_run_goes_to_train_and_replays_exactly(console):
    j = console.new()
    sid, partial = j["session"], j["file"]
    for seq in range(10):
        st, j = console.step(sid, seq, 1)
        assert st == 200
        if j["done"]:
            break
    assert j["status"] == "solved" and os.path.basename(os.path.dirname(j["file"])) == "train"
    assert not os.path.exists(partial)
    assert console.step(sid, j["seq"], 1)[0] == 410
    _, ep = only_episode(j["file"])
    assert ep.outcome[-1] == Outcome.GOAL and ep.stats["complete"] is True
    # the stored rest state + key reproduce the recorded result (the trace is replayable)
    be = make_backend("native", [build_terrain(TerrainSpec.from_json(ep.terrain_spec))], nthread=1)
    res = be.run_actions(np.zeros(ep.steps, np.int64), RestState(ep.qpos, ep.qvel), ep.action.astype(np.int64),
                         ep.key, goal_x=ep.goal_x)
    np.testing.assert_allclose(res.pose, ep.next_pose, atol=1e-9)


def test_declared_stuck_run_goes_to_failed(console):
    sid = console.new()["session"]
    assert console.step(sid, 0, 3)[0] == 200
    st, j = console.call(f"/api/session/{sid}/finish", {"seq": 1, "reason": "stuck"})
    assert st == 200 and j["status"] == "failed:stuck" and j["done"]
    assert os.path.basename(os.path.dirname(j["file"])) == "failed"
    _, ep = only_episode(j["file"])
    assert ep.status == "failed:stuck" and [e["rule"] for e in ep.stats["rule_events"]] == ["declared_stuck"]


def test_leaving_the_corridor_fails_the_run(tmp_path):
    c = Console(ConsoleConfig(out=str(tmp_path), spec_for=narrow_flat))
    try:
        j = c.new()
        for seq in range(12):
            st, j = c.step(j["session"], seq, "forward_left")
            assert st == 200
            if j["done"]:
                break
        assert j["status"] == "failed:left_corridor" and "/failed/" in j["file"]
        assert only_episode(j["file"])[1].outcome[-1] == Outcome.LEFT_CORRIDOR
    finally:
        c.close()


def test_runs_never_stepped_leave_no_recording_and_give_their_terrain_back(tmp_path):
    """Issue 40: runs started and never stepped (a reloaded or closed tab) left 0-step
    recordings in partial/ and used up terrain numbers. Now they write nothing, and a
    dropped one's terrain goes to the next new run; runs that were stepped keep theirs."""
    c = Console(ConsoleConfig(out=str(tmp_path), seed=1, spec_for=short_flat, max_sessions=3, idle_s=0.0))
    try:
        a, b, d = c.new(), c.new(), c.new()
        assert [a["terrain_id"], b["terrain_id"], d["terrain_id"]] == [0, 1, 2]
        assert c.step(b["session"], 0, 1)[0] == 200  # only b is stepped
        assert glob.glob(os.path.join(str(tmp_path), "*", "*.parquet")) == [b["file"]]
        # the least recently used go to make room (idle_s 0): a, then d (b's step came after them)
        e = c.new()
        assert a["session"] not in c.srv.console.sessions and e["terrain_id"] == 0  # a's terrain, given back
        f = c.new()
        assert d["session"] not in c.srv.console.sessions and f["terrain_id"] == 2
        assert c.srv.console.next_terrain == 3  # no terrain used up by a run never stepped
        g = c.new()  # drops b, which was stepped: its terrain stays its own (its recording holds it)
        assert b["session"] not in c.srv.console.sessions and g["terrain_id"] == 3
        assert glob.glob(os.path.join(str(tmp_path), "*", "*.parquet")) == [b["file"]]
    finally:
        c.close()
    srv = make_server(ConsoleConfig(out=str(tmp_path), seed=1, spec_for=short_flat), 0)  # a restart
    try:
        assert srv.console.next_terrain == 2  # after b's recording: the unstepped runs' terrains are free again
    finally:
        srv.server_close()


def test_new_server_continues_terrain_numbers(console):
    runs = [console.new() for _ in range(2)]
    for j in runs:
        assert console.step(j["session"], 0, 3)[0] == 200  # recorded: their terrains are taken
    ids = {j["terrain_id"] for j in runs}
    srv = make_server(console.config, 0)
    try:
        assert srv.console.next_terrain > max(ids)
    finally:
        srv.server_close()


# --------------------------------------------------------------------------------------
# Human evaluation mode
# --------------------------------------------------------------------------------------


def test_evaluation_refuses_a_third_reverse_and_records_it(evaluation):
    j = evaluation.new()
    sid = j["session"]
    assert j["mode"] == "evaluation"
    assert evaluation.step(sid, 0, "backward")[0] == 200
    assert evaluation.step(sid, 1, "backward_left")[0] == 200
    st, r = evaluation.step(sid, 2, "backward_right")
    assert st == 422 and r["code"] == "rule" and "more than 2" in r["error"]
    assert evaluation.step(sid, 2, "spin_left")[0] == 200  # refused action did not use the step
    assert evaluation.step(sid, 3, "backward")[0] == 200  # the count restarts
    st, j = evaluation.call(f"/api/session/{sid}/finish", {"seq": 4, "reason": "stuck"})
    assert os.path.basename(os.path.dirname(j["file"])) == "evaluation"
    _, ep = only_episode(j["file"])
    assert [ACTION_NAMES[a] for a in ep.action] == ["backward", "backward_left", "spin_left", "backward"]
    rules = [e for e in ep.stats["rule_events"] if e["rule"] == "reverse_limit"]
    assert len(rules) == 1 and rules[0]["step"] == 2 and rules[0]["action"] == "backward_right"
    assert ep.stats["mode"] == "evaluation" and ep.status == "failed:stuck"


def test_evaluation_solved_run_also_goes_to_evaluation(evaluation):
    j = evaluation.new()
    for seq in range(10):
        j = evaluation.step(j["session"], seq, 1)[1]
        if j["done"]:
            break
    assert j["status"] == "solved" and "/evaluation/" in j["file"]


def test_console_command_rejects_bad_settings(capsys):
    from cloning.app.cli import main

    assert main(["console", "--seed", "-1", "--out", "/nonexistent-root-dir/x"]) == 2
    assert "seed" in capsys.readouterr().err
    assert main(["console", "--step-budget", "0"]) == 2
    assert "max_steps" in capsys.readouterr().err


# --------------------------------------------------------------------------------------
# End to end in a real browser
# --------------------------------------------------------------------------------------


def _chromium() -> str:
    path = shutil.which("chromium") or ("/usr/bin/chromium" if os.path.exists("/usr/bin/chromium") else None)
    if path is None:
        pytest.skip("chromium not found (Debian: apt-get install chromium); the browser test needs a real Chromium")
    return path


def test_browser_drive_records_a_loadable_demonstration(tmp_path):
    from playwright.sync_api import sync_playwright

    exe = _chromium()
    c = Console(ConsoleConfig(out=str(tmp_path), seed=1, spec_for=short_flat))
    keys = ["a", "6", "8", "w", "Numpad8", "button", "8"]  # spin left, spin right, forward to the far end
    key_action = {"a": 3, "6": 4, "8": 1, "w": 1, "Numpad8": 1, "button": 1}
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS)
            try:
                page = browser.new_page(viewport={"width": 1280, "height": 720})
                errors = []
                page.on("pageerror", lambda e: errors.append(str(e)))
                page.goto(c.url + "/")
                page.wait_for_selector('body[data-step="0"][data-busy="false"]', timeout=30_000)
                sid = page.text_content("#session")
                # a second tab is a second run
                other = browser.new_page()
                other.goto(c.url + "/")
                other.wait_for_selector('body[data-step="0"][data-busy="false"]', timeout=30_000)
                other_sid = other.text_content("#session")
                assert other_sid != sid
                other.close()
                pressed = []
                for key in keys:
                    before = page.get_attribute("#range", "src"), page.get_attribute("#reflectance", "src")
                    n = int(page.get_attribute("body", "data-step"))
                    if key == "button":
                        page.click('#keypad button[data-action="1"]')  # the on-screen forward button
                    else:
                        page.keyboard.press(key)
                    page.wait_for_selector(f'body[data-step="{n + 1}"][data-busy="false"]', timeout=15_000)
                    after = page.get_attribute("#range", "src"), page.get_attribute("#reflectance", "src")
                    assert after[0].startswith("data:image/png") and after[0] != before[0] and after[1] != before[1]
                    name = ACTION_NAMES[key_action[key]]
                    assert f"last action: {name} " in page.text_content("#last")
                    pressed.append(key)
                    if page.get_attribute("body", "data-done") == "true":
                        break
                assert page.get_attribute("body", "data-status") == "solved", page.text_content("#message")
                assert page.is_disabled('#keypad button[data-action="1"]')  # no input after the end
                assert "solved" in page.text_content("#message").lower() or "complete" in page.text_content("#message")
                shot = os.environ.get("EMU_CONSOLE_SCREENSHOT")
                if shot:
                    page.screenshot(path=shot)
                assert not errors, errors
                path = page.text_content("#file")
            finally:
                browser.close()
    finally:
        c.close()
    assert os.path.basename(os.path.dirname(path)) == "train"
    tf, ep = only_episode(path)
    want = [key_action[k] for k in pressed]
    assert ep.action.tolist() == want and ep.instructor == "human" and ep.status == "solved"
    assert ep.outcome[-1] == Outcome.GOAL and tf.metadata["complete"] is True
    assert ep.qpos.shape == (len(want), 11) and np.all(np.isnan(ep.footprint))
    # the closed second tab never stepped its run: no recording of it (issue 40)
    assert glob.glob(os.path.join(str(tmp_path), "partial", "*.parquet")) == []
    assert not [f for f in glob.glob(os.path.join(str(tmp_path), "*", "*")) if other_sid in f]


def test_a_stray_file_in_partial_is_skipped_not_a_server_error(tmp_path, capsys):
    """Issue 40: ``partial/s1_t00999999_x.parquet`` once made every new run fail with a 500
    (the next terrain number was past the random sequences). Files that are not this
    console's recordings, and numbers past the sequences, are skipped with one line."""
    from cloning.console.session import FOLDERS, first_free_terrain

    for d in FOLDERS:
        (tmp_path / d).mkdir()
    cfg = ConsoleConfig(out=str(tmp_path), seed=1)
    (tmp_path / "train" / "s1_t00004_ab12cd34ef56.parquet").write_bytes(b"")
    (tmp_path / "partial" / "s1_t00999999_x.parquet").write_bytes(b"")
    (tmp_path / "partial" / "s1_t00007_notes.txt").write_bytes(b"")  # not a recording's name
    (tmp_path / "failed" / "s2_t00050_ab12cd34ef56.parquet").write_bytes(b"")  # another seed's
    assert first_free_terrain(cfg) == 5
    err = capsys.readouterr().err
    assert "skipping partial/s1_t00999999_x.parquet: terrain number 999999" in err and len(err.splitlines()) == 1
