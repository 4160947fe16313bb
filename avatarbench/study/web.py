"""The local web study (`avatarbench study serve S`): a small Flask app that shows a study
folder's side-by-side clips to raters, one HIT per page, and keeps their answers in SQLite.

A rater opens the start page, reads MetaAvatar's instruction (pick the clip whose cloth
deformation looks more realistic, or "Not playing"), types a rater id (a blank one gets a
generated id, shown to them) and then sees one clip per page with the choices left / right /
not playing. Each rater sees the clips in their own order, shuffled with a generator seeded from
``study.json``'s seed and the rater id, so a rater who comes back (or a restarted server) gets
the same order. A clip is served only to raters who have not answered it and only while it has
fewer than ``raters_per_clip`` answers; catch trials are served like every other clip.

Answers live in ``S/web.sqlite`` (WAL journal, every answer committed before the reply, so a
crash or restart loses nothing). A rater answers a clip once (a UNIQUE constraint; a second
answer is refused and the first kept). `export_answers` writes them in the crowd-sourcing import
format, and `sync_answers` stores them as the study's answer set ``answers/web.csv``, which is
what the scores read.
"""
from __future__ import annotations

import hashlib
import io
import re
import secrets
import sqlite3
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING

from avatarbench.geometry import atomic_write_bytes
from avatarbench.study.folder import CHOICES, Study, StudyError

if TYPE_CHECKING:  # flask is imported where it is used, so importing this module stays light
    import flask
    import pandas as pd

__all__ = ["create_app", "serve", "make_server", "export_answers", "sync_answers", "clip_order", "DB_NAME",
           "EXPORT_COLUMNS", "RATER_ID_PATTERN", "new_rater_id"]

DB_NAME = "web.sqlite"
# the crowd-sourcing batch results columns that `avatarbench study import` reads
EXPORT_COLUMNS = ("HITId", "AssignmentId", "WorkerId", "Input.clip_id", "Answer.choice")
# rater ids appear in URLs and in answer files: letters, digits and . _ @ - only
RATER_ID_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._@-]{0,63}")
RATER_ID_BITS = 128  # of a generated rater id
CHOICE_LABELS = {"left": "Left", "right": "Right", "not_playing": "Not playing"}

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS answers (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    clip_id TEXT NOT NULL,
    worker_id TEXT NOT NULL,
    choice TEXT NOT NULL CHECK (choice IN ('left', 'right', 'not_playing')),
    answered_at TEXT NOT NULL,
    position INTEGER NOT NULL CHECK (position >= 1),
    UNIQUE (worker_id, clip_id),
    UNIQUE (worker_id, position)
);
"""


# ---------------------------------------------------------------------------------------------
# the study's HITs and the database


class _Hits:
    """What the web study needs from ``hits.csv``: the clips in file order, their videos (paths
    inside ``clips/``) and the methods on each side."""

    def __init__(self, study: Study, *, check_videos: bool = False):
        hits = study.hits()
        if not len(hits):
            raise StudyError(f"{study.hits_path}: no HITs")
        self.clip_ids: list[str] = list(hits["clip_id"])
        self.video: dict[str, str] = {}
        self.sides: dict[str, tuple[str, str]] = {}
        for row in hits.itertuples(index=False):
            video = Path(row.video)
            if video.is_absolute() or len(video.parts) != 2 or video.parts[0] != "clips":
                raise StudyError(f"{study.hits_path}: clip {row.clip_id}: video {row.video!r} is not a file in "
                                 f"clips/ (the web study serves clips/ only)")
            if check_videos and not (study.root / video).is_file():
                raise StudyError(f"{study.root / video}: clip {row.clip_id}'s video is missing")
            self.video[row.clip_id] = video.name
            self.sides[row.clip_id] = (row.left_method, row.right_method)
        self.video_names = set(self.video.values())
        # which answers the database holds depends on which method is on which side of each clip
        key = "\n".join(f"{c}\t{left}\t{right}" for c, (left, right) in sorted(self.sides.items()))
        self.fingerprint = hashlib.sha256(key.encode()).hexdigest()


def _default_db(study: Study, db_path: str | Path | None) -> Path:
    return Path(db_path) if db_path is not None else study.root / DB_NAME


def _connect(db: Path) -> sqlite3.Connection:
    # autocommit mode: each statement commits at once unless a transaction is opened explicitly
    conn = sqlite3.connect(db, timeout=30, isolation_level=None, check_same_thread=False)
    conn.row_factory = sqlite3.Row
    conn.execute("PRAGMA busy_timeout = 30000")
    conn.execute("PRAGMA synchronous = FULL")  # an answer acknowledged to a rater is on disk
    return conn


def _open_db(db: Path, hits: _Hits, *, create: bool) -> sqlite3.Connection:
    """Open (or create) the answers database and check that it belongs to these HITs."""
    if not create and not db.is_file():
        raise StudyError(f"{db}: no web-study database")
    db.parent.mkdir(parents=True, exist_ok=True)
    try:
        conn = _connect(db)
        conn.execute("PRAGMA journal_mode = WAL")
        conn.executescript(_SCHEMA)
        row = conn.execute("SELECT value FROM meta WHERE key = 'hits'").fetchone()
        n_answers = conn.execute("SELECT COUNT(*) FROM answers").fetchone()[0]
    except sqlite3.DatabaseError as exc:
        raise StudyError(f"{db}: not a web-study database ({exc})") from None
    if row is not None and row[0] != hits.fingerprint and n_answers:
        conn.close()
        raise StudyError(f"{db}: holds {n_answers} answer(s) to a different hits.csv (was the study rebuilt?); "
                         f"move the database away to start a new web study")
    if row is None or row[0] != hits.fingerprint:
        conn.execute("INSERT OR REPLACE INTO meta (key, value) VALUES ('hits', ?)", (hits.fingerprint,))
    unknown = [r[0] for r in conn.execute("SELECT DISTINCT clip_id FROM answers") if r[0] not in hits.sides]
    if unknown:
        conn.close()
        raise StudyError(f"{db}: answers to clip(s) not in hits.csv: {', '.join(sorted(unknown))}")
    return conn


def _assignment_id(worker_id: str, clip_id: str) -> str:
    """A stable id of one web answer: a rater answers a clip once, so (rater, clip) names it."""
    return "web-" + hashlib.sha256(f"{worker_id}\0{clip_id}".encode()).hexdigest()[:16]


def clip_order(clip_ids: list[str], seed: int, rater_id: str) -> list[str]:
    """The order in which ``rater_id`` is offered the clips: a permutation of ``clip_ids``
    drawn with ``numpy.random.default_rng([seed, k])``, k a SHA-256 digest of the rater id (stable
    across processes, unlike Python's ``hash``)."""
    import numpy as np

    k = int.from_bytes(hashlib.sha256(rater_id.encode()).digest()[:8], "big")
    rng = np.random.default_rng([int(seed), k])
    return [clip_ids[i] for i in rng.permutation(len(clip_ids))]


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


# ---------------------------------------------------------------------------------------------
# pages (Jinja templates; Flask autoescapes render_template_string)

_LAYOUT = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><meta name="viewport" content="width=device-width, initial-scale=1">
<title>{{ title }}</title>
<style>
 body { font-family: sans-serif; max-width: 60rem; margin: 2rem auto; padding: 0 1rem; color: #222; }
 h1 { font-size: 1.5rem; } .rater { color: #555; font-size: .9rem; }
 /* side-by-side clips are two square tiles (2:1): the stage is as wide as 55vh of height allows,
    so the whole clip and the choices below it fit on one screen */
 .stage { max-width: calc(55vh * 2); margin: 0 auto .8rem; }
 .task { font-size: 1.1rem; margin: .6rem 0; }
 video { width: 100%; height: auto; background: #000; display: block; }
 .sides { display: flex; justify-content: space-between; font-weight: bold; margin-bottom: .3rem; }
 fieldset { border: 1px solid #ccc; padding: .8rem; } label { margin-right: 2rem; font-size: 1.1rem; }
 button { font-size: 1.1rem; padding: .4rem 1.5rem; }
 .notice { background: #fff4c4; padding: .6rem; border: 1px solid #e0c060; margin: .5rem 0; }
 .error { background: #fde2e2; padding: .6rem; border: 1px solid #d08080; }
</style></head>
<body>{% block body %}{% endblock %}</body></html>
"""

_INSTRUCTION = ("You will see two videos of a clothed person side by side, left and right. Pick the one whose "
                "cloth deformation looks more realistic. If a video does not play, choose \u201cNot playing\u201d.")

_START = """{% extends layout %}{% block body %}
<h1>Which clothing looks more realistic?</h1>
<p id="instruction">{{ instruction }}</p>
<p>There are {{ n_clips }} clips; answer as many as you like. You can stop at any time and come back with
the same rater id to go on where you left off.</p>
<form method="post" action="{{ url_for('start') }}" id="start-form">
 {% if needs_code %}<label for="code">Access code</label>
 <input type="password" id="code" name="code" autocomplete="off" required>
 {% endif %}<label for="rater_id">Rater id</label>
 <input type="text" id="rater_id" name="rater_id" maxlength="64" autocomplete="off"
        placeholder="leave blank to get one">
 <button type="submit" id="start">Start</button>
</form>
{% endblock %}"""

_HIT = """{% extends layout %}{% block body %}
<p class="rater">Rater <b id="rater">{{ rater_id }}</b> &middot;
 answered so far: <span id="answered">{{ answered }}</span></p>
{% if new_rater %}<p class="notice" id="new-rater">Your rater id is <b>{{ rater_id }}</b>. Note it down to come
back later and go on where you left off.</p>{% endif %}
<p id="instruction" class="task">{{ instruction }}</p>
<div class="stage"><div class="sides"><span>Left</span><span>Right</span></div>
<video id="clip" src="{{ url_for('clip', filename=video) }}" autoplay loop muted playsinline controls
       preload="auto"></video></div>
<form method="post" action="{{ url_for('answer', rater_id=rater_id) }}" id="hit-form">
 <input type="hidden" name="clip_id" id="clip_id" value="{{ clip_id }}">
 <fieldset><legend>Which looks more realistic?</legend>
 {% for value, label in choices %}<label><input type="radio" name="choice" value="{{ value }}"
   id="choice-{{ value }}" required> {{ label }}</label>{% endfor %}
 <button type="submit" id="submit">Submit</button>
 </fieldset>
</form>
{% endblock %}"""

_DONE = """{% extends layout %}{% block body %}
<p class="rater">Rater <b id="rater">{{ rater_id }}</b></p>
<h1 id="done">Thank you!</h1>
<p>There are no more clips for you: you answered <span id="answered">{{ answered }}</span> clip(s), and the
others have all the answers they need.</p>
{% endblock %}"""

_MESSAGE = """{% extends layout %}{% block body %}
<h1>{{ title }}</h1>
<p class="error" id="error">{{ message }}</p>
{% if rater_id %}<p><a id="continue" href="{{ url_for('rater', rater_id=rater_id) }}">Go on with the next clip</a></p>
{% else %}<p><a href="{{ url_for('index') }}">Back to the start page</a></p>{% endif %}
{% endblock %}"""


# ---------------------------------------------------------------------------------------------
# the app


def _session_key(db: Path) -> str:
    """The key that signs the access-code cookies, kept in the database's ``meta`` table so a
    restarted server still knows the raters who gave the code."""
    conn = _connect(db)
    try:
        conn.execute("INSERT OR IGNORE INTO meta (key, value) VALUES ('session_key', ?)", (secrets.token_hex(32),))
        return conn.execute("SELECT value FROM meta WHERE key = 'session_key'").fetchone()[0]
    finally:
        conn.close()


def new_rater_id(taken: set[str] = frozenset()) -> str:
    """A generated rater id: ``rater-`` and 128 random bits from the OS (32 hex digits), so an
    id cannot be guessed; not one of ``taken``."""
    while True:
        rater_id = "rater-" + secrets.token_hex(RATER_ID_BITS // 8)
        if rater_id not in taken:
            return rater_id


def create_app(study_dir: str | Path, *, db_path: str | Path | None = None,
               access_code: str | None = None) -> "flask.Flask":
    """The web study of the study folder ``study_dir`` as a Flask app. Answers go to
    ``db_path`` (default ``study_dir/web.sqlite``, created if missing). With ``access_code``, the
    start page asks for it and every other page (the clips, answers and progress included) is
    refused to a browser that has not given it. Raises `StudyError` if the folder, its
    ``hits.csv`` or a clip is unusable, or the database holds answers to other HITs."""
    import flask

    study = Study(study_dir)
    info = study.info()
    raters_per_clip = int(info.raters_per_clip)
    if raters_per_clip < 1:
        raise StudyError(f"{study.info_path}: raters_per_clip must be at least 1, not {raters_per_clip}")
    hits = _Hits(study, check_videos=True)
    db = _default_db(study, db_path)
    _open_db(db, hits, create=True).close()

    if access_code is not None and not access_code.strip():
        raise StudyError("the study's access code is empty; give a code or none")
    app = flask.Flask(__name__)
    app.config.update(STUDY_DIR=str(study.root), STUDY_DB=str(db), SESSION_COOKIE_HTTPONLY=True,
                      SESSION_COOKIE_SAMESITE="Lax")
    app.jinja_env.globals.update(layout=app.jinja_env.from_string(_LAYOUT), instruction=_INSTRUCTION,
                                 needs_code=access_code is not None)
    # what a browser that gave the code holds: changes with the code, so a new code shuts out the old
    code_tag = None if access_code is None else hashlib.sha256(access_code.encode()).hexdigest()
    if access_code is not None:
        app.secret_key = _session_key(db)

    def conn() -> sqlite3.Connection:
        if "study_db" not in flask.g:
            flask.g.study_db = _connect(db)
        return flask.g.study_db

    @app.teardown_appcontext
    def _close(_exc):
        c = flask.g.pop("study_db", None)
        if c is not None:
            c.close()

    def page(template: str, status: int = 200, **values):
        resp = flask.make_response(flask.render_template_string(template, **values), status)
        resp.headers["Cache-Control"] = "no-store"  # a page is the rater's current state, never reuse it
        return resp

    def refuse(status: int, title: str, message: str, rater_id: str | None = None):
        return page(_MESSAGE, status, title=title, message=message, rater_id=rater_id)

    @app.before_request
    def _require_code():
        if code_tag is None or flask.request.endpoint in ("index", "start", None):
            return None
        if secrets.compare_digest(str(flask.session.get("access", "")), code_tag):
            return None
        if flask.request.method == "GET" and flask.request.endpoint == "rater":  # back to the code
            return flask.redirect(flask.url_for("index"), 303)
        return refuse(403, "Access code needed", "This study asks for its access code on the start page.")

    def valid_rater(rater_id: str) -> bool:
        return RATER_ID_PATTERN.fullmatch(rater_id) is not None

    def next_clip(c: sqlite3.Connection, rater_id: str) -> tuple[str | None, int]:
        """The rater's next clip (None: nothing left) and how many they answered."""
        mine = {r[0] for r in c.execute("SELECT clip_id FROM answers WHERE worker_id = ?", (rater_id,))}
        counts = dict(c.execute("SELECT clip_id, COUNT(*) FROM answers GROUP BY clip_id").fetchall())
        for clip_id in clip_order(hits.clip_ids, info.seed, rater_id):
            if clip_id not in mine and counts.get(clip_id, 0) < raters_per_clip:
                return clip_id, len(mine)
        return None, len(mine)

    @app.get("/")
    def index():
        return page(_START, title="Perceptual study", n_clips=len(hits.clip_ids))

    @app.post("/start")
    def start():
        if code_tag is not None:
            given = hashlib.sha256(flask.request.form.get("code", "").encode()).hexdigest()
            if not secrets.compare_digest(given, code_tag):
                return refuse(403, "Wrong access code", "That is not this study's access code.")
            flask.session["access"] = code_tag
        rater_id = flask.request.form.get("rater_id", "").strip()
        new = not rater_id
        if new:
            # an identity, not an experimental choice: it must differ between raters and
            # restarts, so it is drawn from the OS, not from the study's seed
            rater_id = new_rater_id({r[0] for r in conn().execute("SELECT DISTINCT worker_id FROM answers")})
        elif not valid_rater(rater_id):
            return refuse(400, "Invalid rater id", "A rater id has 1 to 64 letters, digits or . _ @ - and starts "
                                                   "with a letter or digit.")
        return flask.redirect(flask.url_for("rater", rater_id=rater_id, **({"new": 1} if new else {})), 303)

    @app.get("/r/<rater_id>/")
    def rater(rater_id: str):
        if not valid_rater(rater_id):
            return refuse(400, "Invalid rater id", f"{rater_id!r} is not a valid rater id.")
        clip_id, answered = next_clip(conn(), rater_id)
        if clip_id is None:
            return page(_DONE, title="Thank you", rater_id=rater_id, answered=answered)
        return page(_HIT, title="Which looks more realistic?", rater_id=rater_id, answered=answered,
                    clip_id=clip_id, video=hits.video[clip_id], choices=list(CHOICE_LABELS.items()),
                    new_rater=flask.request.args.get("new") == "1")

    @app.post("/r/<rater_id>/answer")
    def answer(rater_id: str):
        form = flask.request.form
        clip_id, choice = form.get("clip_id", ""), form.get("choice", "")
        if not valid_rater(rater_id):
            return refuse(400, "Invalid rater id", f"{rater_id!r} is not a valid rater id.")
        if clip_id not in hits.sides:
            return refuse(400, "Unknown clip", f"There is no clip {clip_id!r} in this study.", rater_id)
        if choice not in CHOICES:
            return refuse(400, "Invalid choice", f"{choice!r} is not one of {', '.join(CHOICES)}.", rater_id)
        c = conn()
        # one write transaction: the position and the insert see the same answers
        c.execute("BEGIN IMMEDIATE")
        try:
            done = c.execute("SELECT COUNT(*) FROM answers WHERE worker_id = ?", (rater_id,)).fetchone()[0]
            c.execute("INSERT INTO answers (clip_id, worker_id, choice, answered_at, position) VALUES (?, ?, ?, ?, ?)",
                      (clip_id, rater_id, choice, _now(), done + 1))
            c.execute("COMMIT")
        except sqlite3.IntegrityError:
            c.execute("ROLLBACK")
            return refuse(409, "Already answered", "You have already answered this clip; your first answer is "
                                                   "kept and this one was not stored.", rater_id)
        except BaseException:
            c.execute("ROLLBACK")
            raise
        return flask.redirect(flask.url_for("rater", rater_id=rater_id), 303)

    @app.get("/clips/<path:filename>")
    def clip(filename: str):
        if filename not in hits.video_names:  # only the study's own clips, nothing else in the folder
            flask.abort(404)
        return flask.send_from_directory(study.clips_dir.resolve(), filename, mimetype="video/mp4"
                                         if filename.lower().endswith(".mp4") else None)

    @app.get("/progress.json")
    def progress():
        c = conn()
        counts = dict(c.execute("SELECT clip_id, COUNT(*) FROM answers GROUP BY clip_id").fetchall())
        # counts only: a rater id is the rater's key to their answers, never listed
        per_rater = sorted(n for (n,) in c.execute("SELECT COUNT(*) FROM answers GROUP BY worker_id"))
        return flask.jsonify(clips=len(hits.clip_ids), raters_per_clip=raters_per_clip,
                             answers=sum(counts.values()),
                             clips_complete=sum(counts.get(c_id, 0) >= raters_per_clip for c_id in hits.clip_ids),
                             raters=len(per_rater), answers_per_rater=per_rater)

    return app


def make_server(study_dir: str | Path, *, host: str = "127.0.0.1", port: int = 8000,
                db_path: str | Path | None = None, access_code: str | None = None):
    """A threaded werkzeug server of `create_app` (port 0 picks a free port; the server's
    ``server_port`` says which). Call ``serve_forever()`` on it, ``shutdown()`` to stop."""
    from werkzeug.serving import make_server as werkzeug_server

    return werkzeug_server(host, port, create_app(study_dir, db_path=db_path, access_code=access_code),
                           threaded=True)


def serve(study_dir: str | Path, *, host: str = "127.0.0.1", port: int = 8000,
          db_path: str | Path | None = None, access_code: str | None = None) -> None:
    """Run the web study of ``study_dir`` until interrupted (Ctrl-C), printing its URL."""
    server = make_server(study_dir, host=host, port=port, db_path=db_path, access_code=access_code)
    shown_host = f"[{host}]" if ":" in host else host
    db = _default_db(Study(study_dir), db_path)
    print(f"Web study of {study_dir} at http://{shown_host}:{server.server_port}/ (answers in {db}; Ctrl-C stops)",
          flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()


# ---------------------------------------------------------------------------------------------
# getting the answers out


def _read_answers(study: Study, db: Path, hits: _Hits) -> list[sqlite3.Row]:
    conn = _open_db(db, hits, create=False)
    try:
        return conn.execute("SELECT * FROM answers ORDER BY id").fetchall()
    finally:
        conn.close()


def export_answers(study_dir: str | Path, out_csv: str | Path, *, db_path: str | Path | None = None) -> Path:
    """Write every web answer to ``out_csv`` in the crowd-sourcing import format
    (`EXPORT_COLUMNS`; HITId is the clip id, AssignmentId a stable id of the answer), plus
    ``SubmitTime`` and ``Answer.position``, atomically. Raises `StudyError` if there is no database."""
    import pandas as pd

    study = Study(study_dir)
    study.info()
    hits = _Hits(study)
    rows = _read_answers(study, _default_db(study, db_path), hits)
    frame = pd.DataFrame({"HITId": [r["clip_id"] for r in rows],
                          "AssignmentId": [_assignment_id(r["worker_id"], r["clip_id"]) for r in rows],
                          "WorkerId": [r["worker_id"] for r in rows],
                          "Input.clip_id": [r["clip_id"] for r in rows],
                          "Answer.choice": [r["choice"] for r in rows],
                          "SubmitTime": [r["answered_at"] for r in rows],
                          "Answer.position": [r["position"] for r in rows]})
    out = Path(out_csv)
    buf = io.StringIO()
    frame.to_csv(buf, index=False)
    atomic_write_bytes(out, buf.getvalue().encode())
    return out


def _answer_frame(rows: list[sqlite3.Row], hits: _Hits) -> "pd.DataFrame":
    import pandas as pd

    def chosen(r: sqlite3.Row) -> str:
        left, right = hits.sides[r["clip_id"]]
        return {"left": left, "right": right}.get(r["choice"], "")

    return pd.DataFrame({"clip_id": [r["clip_id"] for r in rows],
                         "worker_id": [r["worker_id"] for r in rows],
                         "choice": [r["choice"] for r in rows],
                         "chosen_method": [chosen(r) for r in rows],
                         "source": ["human"] * len(rows),
                         "origin": ["web"] * len(rows),
                         "answered_at": [r["answered_at"] for r in rows],
                         "position": [int(r["position"]) for r in rows],
                         "assignment_id": [_assignment_id(r["worker_id"], r["clip_id"]) for r in rows]})


def sync_answers(study_dir: str | Path, *, db_path: str | Path | None = None) -> Path | None:
    """Store the web answers as the study's answer set ``answers/web.csv`` (human answers,
    origin ``web``, the chosen method looked up in ``hits.csv``), replacing an older copy; the
    path, or None if the web study has no database yet."""
    study = Study(study_dir)
    study.info()
    db = _default_db(study, db_path)
    if not db.is_file():
        return None
    hits = _Hits(study)
    return study.write_answers("web", _answer_frame(_read_answers(study, db, hits), hits))
