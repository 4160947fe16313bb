"""The local web study: answers stored exactly as given, once per rater and clip, surviving a
restart; checked through Flask's test client and in a real headless Chromium (Debian's chromium
and chromium-driver, driven by Selenium)."""
from __future__ import annotations

import re
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from avatarbench.study.folder import HIT_COLUMNS, Study, StudyError, StudyInfo
from avatarbench.study.web import EXPORT_COLUMNS, clip_order, create_app, export_answers, sync_answers
from tests.study.conftest import needs_browser

REFERENCE = "metaavatar"
# clip id -> (left method, right method, kind); ids are opaque, as the rater must not learn anything from them
HITS = {
    "k3f9": (REFERENCE, "body-lbs", "study"),
    "a71c": ("nearest-frame", REFERENCE, "study"),
    "x0d2": ("body-lbs", REFERENCE, "study"),
    "m5e8": (REFERENCE, "nearest-frame", "study"),
    "q2b6": ("ground-truth", "body-lbs", "catch"),
}


def write_clip(path: Path, colour: int, n_frames: int = 5, fps: float = 10.0) -> None:
    """A tiny real H.264 clip: 64x32, ``n_frames`` flat frames of one grey level."""
    import imageio_ffmpeg

    writer = imageio_ffmpeg.write_frames(str(path), (64, 32), fps=fps, codec="libx264", pix_fmt_out="yuv420p",
                                         macro_block_size=16)
    writer.send(None)
    for i in range(n_frames):
        writer.send(np.full((32, 64, 3), (colour + 10 * i) % 256, np.uint8))
    writer.close()


def make_study(root: Path, *, raters_per_clip: int = 3, seed: int = 7) -> Study:
    """A study folder by hand: study.json, hits.csv (`HITS`) and one real MP4 per clip."""
    study = Study(root)
    study.clips_dir.mkdir(parents=True)
    study.write_info(StudyInfo(suite="tiny", results=str(root / "results"), results_commit="0" * 40,
                               reference=REFERENCE, methods=("body-lbs", "nearest-frame"),
                               raters_per_clip=raters_per_clip, seed=seed))
    rows = []
    for i, (clip_id, (left, right, kind)) in enumerate(HITS.items()):
        write_clip(study.clips_dir / f"{clip_id}.mp4", 40 * i)
        rows.append({"clip_id": clip_id, "sequence": f"00032-shortshort-act{i}", "left_method": left,
                     "right_method": right, "kind": kind, "split": "test", "subject": "00032",
                     "cloth_type": "shortshort", "action": f"act{i}",
                     "left_cell": "" if left == "ground-truth" else f"cell-{left}",
                     "right_cell": "" if right == "ground-truth" else f"cell-{right}",
                     "frames": "0 1 2 3 4", "video": f"clips/{clip_id}.mp4"})
    study.write_hits(pd.DataFrame(rows, columns=list(HIT_COLUMNS)))
    return study


def chosen_method(clip_id: str, choice: str) -> str:
    left, right, _ = HITS[clip_id]
    return {"left": left, "right": right, "not_playing": ""}[choice]


def db_rows(db: Path) -> list[tuple]:
    """(worker, clip, choice, position) of every stored answer, read from the SQLite file itself."""
    with sqlite3.connect(db) as conn:
        return sorted(conn.execute("SELECT worker_id, clip_id, choice, position FROM answers"))


# ---------------------------------------------------------------------------------------------
# Flask test client

_CLIP_FIELD = re.compile(r'name="clip_id" id="clip_id" value="([^"]+)"')


def shown_clip(client, rater: str) -> str | None:
    """The clip the rater's next page shows (None: the done page)."""
    page = client.get(f"/r/{rater}/")
    assert page.status_code == 200
    text = page.get_data(as_text=True)
    found = _CLIP_FIELD.search(text)
    if found is None:
        assert 'id="done"' in text
        return None
    return found.group(1)


def post(client, rater: str, clip_id: str, choice: str):
    return client.post(f"/r/{rater}/answer", data={"clip_id": clip_id, "choice": choice})


def answer_until_done(client, rater: str, choice: str) -> list[str]:
    """Answer ``choice`` to every clip the rater is shown until the done page; the clips in the
    order shown. A clip shown twice is a failure (and would otherwise loop for ever)."""
    seen = []
    for _ in range(len(HITS) + 1):
        clip_id = shown_clip(client, rater)
        if clip_id is None:
            return seen
        assert clip_id not in seen, f"{rater} was shown {clip_id} again"
        seen.append(clip_id)
        assert post(client, rater, clip_id, choice).status_code == 303
    raise AssertionError(f"{rater} never reached the done page")


@pytest.fixture
def study(tmp_path) -> Study:
    return make_study(tmp_path / "S")


def test_a_rater_sees_every_clip_once_then_the_done_page(study):
    client = create_app(study.root).test_client()
    seen = answer_until_done(client, "ann", "left")
    assert sorted(seen) == sorted(HITS)
    # the order is the rater's own seeded permutation, the same in a fresh app on a fresh database
    assert seen == clip_order(list(HITS), 7, "ann")
    fresh = make_study(study.root.parent / "S2")
    client2 = create_app(fresh.root).test_client()
    assert shown_clip(client2, "ann") == seen[0]
    # raters get different orders: over a few raters the first clip is not always the same
    assert len({clip_order(list(HITS), 7, f"r{i}")[0] for i in range(12)}) > 1
    assert db_rows(study.root / "web.sqlite") == sorted(("ann", c, "left", seen.index(c) + 1) for c in HITS)


def test_duplicate_answer_is_refused_and_the_first_is_kept(study):
    client = create_app(study.root).test_client()
    assert post(client, "bob", "a71c", "right").status_code == 303
    again = post(client, "bob", "a71c", "left")
    assert again.status_code == 409
    assert "already answered this clip" in again.get_data(as_text=True)
    assert db_rows(study.root / "web.sqlite") == [("bob", "a71c", "right", 1)]
    # the refused answer took no position: the next answer is the rater's second
    assert post(client, "bob", "k3f9", "not_playing").status_code == 303
    assert db_rows(study.root / "web.sqlite") == [("bob", "a71c", "right", 1), ("bob", "k3f9", "not_playing", 2)]
    with sqlite3.connect(study.root / "web.sqlite") as conn:
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"  # readers never block the answers


def test_unknown_clip_bad_choice_and_bad_rater_id_are_400(study):
    client = create_app(study.root).test_client()
    assert post(client, "bob", "nope", "left").status_code == 400
    assert post(client, "bob", "k3f9", "middle").status_code == 400
    assert post(client, "bob", "k3f9", "").status_code == 400
    assert post(client, "bad id!", "k3f9", "left").status_code in (400, 404)
    assert client.post("/start", data={"rater_id": "no spaces please"}).status_code == 400
    assert db_rows(study.root / "web.sqlite") == []


def test_a_clip_with_enough_answers_is_no_longer_served(tmp_path):
    study = make_study(tmp_path / "S", raters_per_clip=2)
    client = create_app(study.root).test_client()
    for rater in ("r1", "r2"):
        assert post(client, rater, "x0d2", "left").status_code == 303
    assert post(client, "r1", "m5e8", "right").status_code == 303  # one answer: still open
    seen = answer_until_done(client, "newcomer", "right")
    assert sorted(seen) == sorted(set(HITS) - {"x0d2"})
    # r1 answered x0d2 and m5e8; m5e8 now has two answers, so r2 is offered neither of them
    seen_r2 = answer_until_done(client, "r2", "left")
    assert sorted(seen_r2) == sorted(set(HITS) - {"x0d2", "m5e8"})
    progress = client.get("/progress.json").get_json()
    assert progress["clips"] == 5 and progress["raters_per_clip"] == 2
    assert progress["answers"] == len(db_rows(study.root / "web.sqlite")) == 3 + 4 + 3
    assert progress["raters"] == 3 and progress["answers_per_rater"] == [2, 4, 4]
    assert "newcomer" not in client.get("/progress.json").get_data(as_text=True)  # ids are never listed


def test_blank_rater_id_gets_a_generated_id_shown_to_the_rater(study):
    client = create_app(study.root).test_client()
    start = client.post("/start", data={"rater_id": "  "})
    assert start.status_code == 303
    page = client.get(start.headers["Location"]).get_data(as_text=True)
    rater = re.search(r'id="rater">([^<]+)<', page).group(1)
    assert re.fullmatch(r"rater-[0-9a-f]{32}", rater)  # 128 random bits
    assert 'id="new-rater"' in page and rater in page.split('id="new-rater"')[1]
    other = client.post("/start", data={"rater_id": ""}).headers["Location"]
    assert rater not in other


def test_an_access_code_guards_every_page_but_the_start_and_survives_a_restart(study):
    client = create_app(study.root, access_code="blue-heron").test_client()
    start = client.get("/").get_data(as_text=True)
    assert 'name="code"' in start and 'type="password"' in start
    # without the code: the rater page sends back to the start; answers, clips and progress are refused
    assert client.get("/r/alice/").status_code == 303
    assert client.get("/r/alice/").headers["Location"].endswith("/")
    assert post(client, "alice", "k3f9", "left").status_code == 403
    assert client.get("/clips/k3f9.mp4").status_code == 403
    assert client.get("/progress.json").status_code == 403
    wrong = client.post("/start", data={"code": "blue-hero", "rater_id": "alice"})
    assert wrong.status_code == 403 and "Wrong access code" in wrong.get_data(as_text=True)
    assert db_rows(study.root / "web.sqlite") == []
    # with it: the same requests go through
    assert client.post("/start", data={"code": "blue-heron", "rater_id": "alice"}).status_code == 303
    clip_id = shown_clip(client, "alice")
    assert post(client, "alice", clip_id, "left").status_code == 303
    assert client.get(f"/clips/{clip_id}.mp4").status_code == 200
    assert db_rows(study.root / "web.sqlite") == [("alice", clip_id, "left", 1)]
    # a restarted server keeps the browsers that gave the code; a new code shuts them out
    restarted = create_app(study.root, access_code="blue-heron").test_client()
    restarted.set_cookie("session", client.get_cookie("session").value)
    assert restarted.get("/r/alice/").status_code == 200
    recoded = create_app(study.root, access_code="green-finch").test_client()
    recoded.set_cookie("session", client.get_cookie("session").value)
    assert recoded.get("/r/alice/").status_code == 303
    # no code: every page is open, as for a study on this machine only
    assert create_app(study.root).test_client().get("/r/alice/").status_code == 200
    with pytest.raises(StudyError, match="access code is empty"):
        create_app(study.root, access_code=" ")


def test_pages_do_not_reveal_methods_or_catch_trials(study):
    client = create_app(study.root).test_client()
    start = client.get("/").get_data(as_text=True)
    assert "cloth deformation looks more realistic" in start and "Not playing" in start
    for clip_id in clip_order(list(HITS), 7, "eve"):
        page = client.get("/r/eve/").get_data(as_text=True).lower()
        for secret in ("metaavatar", "body-lbs", "nearest-frame", "ground-truth", "catch", "shortshort", "cell-"):
            assert secret not in page
        assert f'value="{clip_id}"' in page
        post(client, "eve", clip_id, "left")


def test_clips_are_served_from_clips_only_as_mp4(study):
    client = create_app(study.root).test_client()
    video = client.get("/clips/k3f9.mp4")
    assert video.status_code == 200 and video.mimetype == "video/mp4"
    assert video.data == (study.clips_dir / "k3f9.mp4").read_bytes()
    ranged = client.get("/clips/k3f9.mp4", headers={"Range": "bytes=0-9"})  # browsers seek with ranges
    assert ranged.status_code == 206 and ranged.data == video.data[:10]
    (study.clips_dir / "stray.mp4").write_bytes(b"not a clip of this study")
    for path in ("/clips/../study.json", "/clips/%2e%2e/hits.csv", "/clips/..%2fhits.csv", "/clips/stray.mp4",
                 "/clips//etc/passwd", "/web.sqlite"):
        assert client.get(path, follow_redirects=True).status_code == 404, path


def test_export_and_sync_give_every_answer_once(study, tmp_path):
    assert sync_answers(study.root) is None  # no web study yet
    client = create_app(study.root).test_client()
    given = [("u1", "k3f9", "left"), ("u1", "q2b6", "right"), ("u2", "k3f9", "not_playing"), ("u2", "a71c", "left")]
    for rater, clip_id, choice in given:
        post(client, rater, clip_id, choice)
    out = export_answers(study.root, tmp_path / "out" / "web-results.csv")
    exported = pd.read_csv(out, dtype=str, keep_default_na=False)
    assert list(exported.columns[:5]) == list(EXPORT_COLUMNS)
    assert sorted(zip(exported["WorkerId"], exported["Input.clip_id"], exported["Answer.choice"])) == sorted(given)
    assert (exported["HITId"] == exported["Input.clip_id"]).all()
    assert exported["AssignmentId"].is_unique
    again = pd.read_csv(export_answers(study.root, tmp_path / "again.csv"), dtype=str, keep_default_na=False)
    assert list(again["AssignmentId"]) == list(exported["AssignmentId"])  # stable between exports

    path = sync_answers(study.root)
    assert path == study.answers_dir / "web.csv"
    answers = study.answers()
    assert sorted(zip(answers["worker_id"], answers["clip_id"], answers["choice"], answers["chosen_method"])) == \
        sorted((r, c, ch, chosen_method(c, ch)) for r, c, ch in given)
    assert set(answers["source"]) == {"human"} and set(answers["origin"]) == {"web"}
    assert sorted(zip(answers["worker_id"], answers["position"])) == [("u1", 1), ("u1", 2), ("u2", 1), ("u2", 2)]
    assert set(answers["assignment_id"]) == set(exported["AssignmentId"])


def test_a_database_of_other_hits_is_refused(study, tmp_path):
    client = create_app(study.root).test_client()
    post(client, "u1", "k3f9", "left")
    hits = study.hits()
    hits.loc[hits["clip_id"] == "k3f9", ["left_method", "right_method"]] = ["body-lbs", REFERENCE]  # sides swapped
    study.write_hits(hits)
    with pytest.raises(StudyError, match="different hits.csv"):
        create_app(study.root)
    with pytest.raises(StudyError, match="different hits.csv"):
        sync_answers(study.root)


def test_a_missing_clip_is_reported(study):
    (study.clips_dir / "m5e8.mp4").unlink()
    with pytest.raises(StudyError, match="m5e8"):
        create_app(study.root)


# ---------------------------------------------------------------------------------------------
# a real server and a real browser

class Server:
    """`avatarbench.study.web.serve` in its own process, on a free port."""

    def __init__(self, study_dir: Path, log: Path):
        self.log = log.open("a")
        self.proc = subprocess.Popen(
            [sys.executable, "-c", "import sys; from avatarbench.study.web import serve; serve(sys.argv[1], port=0)",
             str(study_dir)], stdout=subprocess.PIPE, stderr=self.log, text=True,
            cwd=Path(__file__).resolve().parents[2])
        line = self.proc.stdout.readline()
        found = re.search(r"(http://127\.0\.0\.1:\d+/)", line)
        assert found, f"the server did not start: {line!r}; see {log}"
        self.url = found.group(1)

    def kill(self) -> None:
        """Stop the server as a crash would (SIGKILL): only what was committed survives."""
        self.proc.kill()
        self.proc.wait(timeout=30)
        self.log.close()


def answer_in_browser(driver, choice: str) -> str:
    """On a HIT page: wait until the video has loaded (it must be a playable MP4), pick
    ``choice``, submit; the clip id answered."""
    from selenium.common.exceptions import NoSuchElementException, StaleElementReferenceException
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    WebDriverWait(driver, 15).until(
        lambda d: d.execute_script("const v = document.querySelector('video'); return v && v.readyState >= 1"))
    duration = driver.execute_script("return document.querySelector('video').duration")
    assert 0.3 < duration < 1.0  # 5 frames at 10 fps: the browser decoded the served MP4's header
    clip_id = driver.find_element(By.ID, "clip_id").get_attribute("value")
    driver.find_element(By.ID, f"choice-{choice}").click()
    driver.find_element(By.ID, "submit").click()
    WebDriverWait(driver, 15, ignored_exceptions=(NoSuchElementException, StaleElementReferenceException)).until(
        lambda d: d.find_elements(By.ID, "done") or
        d.find_element(By.ID, "clip_id").get_attribute("value") != clip_id)
    return clip_id


def start_as(driver, url: str, rater: str) -> str:
    """Type ``rater`` (blank: let the study make one up) on the start page; the rater id the HIT page shows."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    driver.get(url)
    assert "cloth deformation looks more realistic" in driver.find_element(By.ID, "instruction").text
    box = driver.find_element(By.ID, "rater_id")
    box.clear()
    box.send_keys(rater)
    driver.find_element(By.ID, "start").click()
    # the click starts a navigation: wait for the HIT page rather than query the start page
    WebDriverWait(driver, 15).until(lambda d: d.find_elements(By.ID, "rater"))
    return driver.find_element(By.ID, "rater").text


@pytest.mark.slow  # a browser and two server processes end to end
@needs_browser
def test_browser_study_stores_the_clicked_answers_and_survives_a_restart(tmp_path, browser):
    from selenium.webdriver.common.by import By

    study = make_study(tmp_path / "S", raters_per_clip=2)
    db = study.root / "web.sqlite"
    log = tmp_path / "server.log"
    server = Server(study.root, log)
    clicked = []  # (rater, clip, choice, position) as the browser gave them
    try:
        assert start_as(browser, server.url, "alice") == "alice"
        for position, choice in enumerate(["left", "right", "not_playing"], 1):
            clicked.append(("alice", answer_in_browser(browser, choice), choice, position))
        bob = start_as(browser, server.url, "")
        assert re.fullmatch(r"rater-[0-9a-f]{32}", bob)
        assert bob in browser.find_element(By.ID, "new-rater").text  # the generated id is shown to its rater
        for position, choice in enumerate(["right", "left"], 1):
            clicked.append((bob, answer_in_browser(browser, choice), choice, position))
    finally:
        server.kill()

    assert db_rows(db) == sorted(clicked)
    assert sync_answers(study.root) == study.answers_dir / "web.csv"
    answers = study.answers()
    assert sorted(zip(answers["worker_id"], answers["clip_id"], answers["choice"], answers["position"],
                      answers["chosen_method"])) == sorted((*row, chosen_method(row[1], row[2])) for row in clicked)

    server = Server(study.root, log)  # a new process on the same folder
    try:
        assert db_rows(db) == sorted(clicked)  # nothing lost
        alice_done = {clip for rater, clip, _, _ in clicked if rater == "alice"}
        assert start_as(browser, server.url, "alice") == "alice"
        for position in (4, 5):  # two clips left for alice; none is full (bob gave each at most one answer)
            clip_id = answer_in_browser(browser, "left")
            assert clip_id not in alice_done
            alice_done.add(clip_id)
            clicked.append(("alice", clip_id, "left", position))
        assert browser.find_elements(By.ID, "done")
        assert browser.find_element(By.ID, "answered").text == "5"
    finally:
        server.kill()
    assert alice_done == set(HITS)
    assert db_rows(db) == sorted(clicked)
