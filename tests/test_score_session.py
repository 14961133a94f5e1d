"""Sessions (score/session.py, report.py): tools named by port, the summary files, the CLI that
reads them, and start/stop over Zenoh against the running pipeline."""
import csv
import json
import threading
import time

import cv2
import numpy as np
import pytest

from appliance.cli import main
from appliance.config import parse_config
from appliance.config.score import Cup, Score
from appliance.publish.schema import SessionControl, SessionMessage
from appliance.reconstruct.reconstructor import BeanEstimate, Reconstruction, ToolEstimate
from appliance.score import report
from appliance.score.session import Session, SessionScorer
from loopback import free_port as _port

PORTS = [(105.0, -70.0, 160.0), (-105.0, -70.0, 160.0)]
CFG = Score(cups=[Cup(center_mm=(55.0, 30.0, 0.0))])


def tool(tip, track_id, port=None, gap=13.0, held=False):
    tip = np.asarray(tip, float)
    k = np.array([tip + (gap / 2, 0, 0), tip - (gap / 2, 0, 0), tip + (0, -5, 12), tip + (0, -15, 40)])
    return ToolEstimate(k, np.ones((4, 5), bool), np.zeros(4), np.array([0.0, 0.0, 1.0]), 20.0,
                        np.zeros((5, 4, 2)), track_id=track_id, held=held,
                        port_mm=np.full(3, np.nan) if port is None else np.asarray(port, float))


def rec(tools, beans=()):
    return Reconstruction(tuple(tools), tuple(BeanEstimate(np.asarray(p, float), np.ones(5, bool), 0.5, i)
                                              for i, p in beans), 0.5, 10)


def test_tools_are_named_by_port_and_a_track_crossing_over_keeps_them_apart():
    s = Session(CFG, "box0", "ann", "bean-drop", "s1", 100.0, "2026-01-01T00:00:00+00:00", PORTS)
    for i in range(60):
        t = 100.0 + i / 30
        a = tool((i, 0, 30), 1, PORTS[0] if i > 3 else None)         # its port fixed from frame 4
        # track 2 is the left tool's, then (frame 40 on) passes to the right one's estimate
        b = tool((-i, 20, 30), 2, PORTS[1]) if i < 40 else tool((i, 0, 30), 2, PORTS[0])
        s.update(rec([a] if i >= 40 else [a, b]), t)
    assert s.paths.names() == ["port0", "port1"]
    assert s.paths.count("port0") == 60               # the frames before its port was known too
    assert s.paths.count("port1") == 40
    m = s.message()
    got = {t.tool: t for t in m.tools}
    assert abs(got["port0"].path_length_mm - 59.0) < 1.0 and abs(got["port1"].path_length_mm - 39.0) < 1.0
    assert got["port0"].port_mm == list(PORTS[0])
    assert m.bimanual is not None and m.bimanual.tools == ["port0", "port1"]


def test_a_held_tool_is_not_seen():
    s = Session(CFG, "box0", "", "bean-drop", "s2", 0.0, "x", PORTS)
    for i in range(60):
        s.update(rec([tool((i, 0, 30), 1, PORTS[0], held=10 <= i < 20)]), i / 30)
    t, tip, _ = s.path("port0")
    assert np.isnan(tip[10:20]).all() and np.isfinite(tip[:10]).all()
    m = s.message()
    assert abs(m.tools[0].time_out_of_view_s - 10 / 30) < 0.05
    assert abs(m.tools[0].path_length_mm - (9 + 39)) < 1.0     # nothing across the 10 frames held


def _session_with_a_placement():
    s = Session(CFG, "box0", "ann", "bean-drop", "20260101-090000-ann-bean-drop", 0.0,
                "2026-01-01T09:00:00+00:00", PORTS)
    bean = np.array([0.0, 0.0, 2.5])
    for i in range(200):
        t = i / 30
        if t < 1.0:
            tip, gap, beans = bean + (0, 0, 30 * (1 - t)), 13.0, [(1, bean)]
        elif t < 1.5:
            tip, gap, beans = bean, 13.0 - 11.0 * min((t - 1.0) / 0.3, 1), [(1, bean)]
        elif t < 3.5:
            tip = bean + (np.array([55.0, 30.0, 40.0]) - bean) * min((t - 1.5) / 1.5, 1)
            gap, beans = 2.0, [(1, tip)]
        else:
            tip, gap, beans = np.array([55.0, 30.0, 40.0]), 13.0, []
        s.update(rec([tool(tip, 1, PORTS[0], gap)], beans), t)
    s.finish()
    return s


def test_summary_files_json_csv_and_plot(tmp_path):
    s = _session_with_a_placement()
    msg = s.message("stopped")
    assert [e.kind for e in msg.events] == ["picked_up", "placed"] and msg.beans_placed == 1
    folder = report.write_summary(tmp_path / "sessions" / s.session_id, msg, s, CFG)
    back = report.read_summary(folder)
    assert back.summary_dir == str(folder) and back.beans_placed == 1 and back.v == 1
    rows = list(csv.reader(open(folder / "summary.csv")))
    assert rows[0] == ["metric", "port0"] and rows[1][0] == "path length (mm)"
    assert float(rows[1][1]) == pytest.approx(msg.tools[0].path_length_mm)
    events = list(csv.DictReader(open(folder / "events.csv")))
    assert [e["event"] for e in events] == ["picked_up", "placed"] and events[1]["cup"] == "0"
    tracks = list(csv.DictReader(open(folder / "tracks.csv")))
    assert len(tracks) == 200 and tracks[0]["tool"] == "port0"
    img = cv2.imread(str(folder / "paths.png"))
    assert img is not None and img.shape[1] == 2 * report.PANEL[0]
    assert (folder / "paths.png").stat().st_size < 200_000
    assert "beans placed 1" in report.format_summary(back)


def test_cli_summary_and_list_read_the_state_directory(tmp_path, capsys):
    s = _session_with_a_placement()
    report.write_summary(tmp_path / "sessions" / s.session_id, s.message("stopped"), s, CFG)
    conf = tmp_path / "box.toml"
    conf.write_text(f'[score]\nstate_dir = "{tmp_path}"\n')
    assert main(["session", "list", "-c", str(conf)]) == 0
    assert s.session_id in capsys.readouterr().out
    assert main(["session", "summary", "-c", str(conf)]) == 0
    assert "beans placed 1, drops 0" in capsys.readouterr().out
    assert main(["session", "summary", str(tmp_path / "sessions" / s.session_id), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["session_id"] == s.session_id
    assert main(["session", "summary", str(tmp_path / "nothing")]) == 2


def test_scorer_start_stop_and_the_same_start_again(tmp_path):
    written = []
    sc = SessionScorer(Score(publish_interval_s=0.5), "box0", PORTS, tmp_path,
                       lambda folder, msg, s, cfg: written.append(folder) or folder)
    assert sc.update(rec([]), 0.0) == []                               # idle: nothing
    sc.command(SessionControl(action="start", trainee="ann", session_id="a1"))
    out = sc.update(rec([tool((0, 0, 30), 1, PORTS[0])]), 1.0)
    assert [(m.state, m.session_id) for m in out] == [("running", "a1")]
    sc.command(SessionControl(action="start", trainee="ann", session_id="a1"))   # resent: no restart
    assert sc.update(rec([tool((1, 0, 30), 1, PORTS[0])]), 1.1) == []
    assert sc.update(rec([tool((2, 0, 30), 1, PORTS[0])]), 1.6)[0].elapsed_s == pytest.approx(0.6)
    sc.command(SessionControl(action="start", trainee="bob", session_id="b1"))   # stops a1 first
    out = sc.update(rec([]), 2.0)
    assert [(m.state, m.session_id) for m in out] == [("stopped", "a1"), ("running", "b1")]
    assert out[0].summary_dir == str(tmp_path / "sessions" / "a1") and written == [tmp_path / "sessions" / "a1"]
    sc.command(SessionControl(action="stop"))
    assert sc.update(rec([]), 3.0)[0].state == "stopped" and sc.session is None


def test_start_and_stop_over_zenoh_score_the_running_pipeline(tmp_path):
    from appliance.pipeline.loop import Pipeline
    from appliance.publish.publisher import Publisher
    from appliance.tools import session as client

    endpoint = f"tcp/127.0.0.1:{_port()}"
    cfg = parse_config({"detector": {"type": "oracle"}, "source": {"fake": {"clip_frames": 20, "fps": 20}},
                        "zenoh": {"listen": [endpoint]}, "reconstruct": {"ports": PORTS},
                        "score": {"state_dir": str(tmp_path), "cups": [{"center_mm": [55.0, 30.0, 0.0]}]}})
    p = Pipeline(cfg)
    pub = Publisher(cfg.zenoh, cfg.box, status=p.status, on_control=p.on_control)
    pub.serve_sessions(p.on_session_control)
    p.publisher = pub
    runner = threading.Thread(target=p.run, kwargs={"duration_s": 20.0})
    runner.start()
    try:
        running = client.send([endpoint], cfg.zenoh.prefix, cfg.box,
                              SessionControl(action="start", trainee="ann", session_id="z1"), wait_s=10.0)
        assert running.state == "running" and running.trainee == "ann"
        time.sleep(2.5)
        stopped = client.send([endpoint], cfg.zenoh.prefix, cfg.box, SessionControl(action="stop"), wait_s=10.0)
    finally:
        p.stop.set()
        runner.join(timeout=10)
        pub.close()
    assert stopped.state == "stopped" and stopped.session_id == "z1" and stopped.elapsed_s > 1.0
    assert stopped.tools and stopped.tools[0].tool == "port0" and stopped.tools[0].samples > 5
    p.scorer.wait()
    summary = SessionMessage.model_validate_json((tmp_path / "sessions" / "z1" / "summary.json").read_text())
    assert summary.session_id == "z1" and pub.counts["session_controls"] >= 2


def test_the_running_score_is_computed_off_the_loop_s_thread():
    sc = SessionScorer(Score(publish_interval_s=0.2), "box0", PORTS, background=True)
    sc.command(SessionControl(action="start", session_id="bg"))
    got, t = [], 0.0
    for i in range(200):
        t = i / 30
        got += sc.update(rec([tool((i, 0, 30), 1, PORTS[0])]), t)
        time.sleep(0.002)
    running = [m for m in got if m.state == "running"]
    assert len(running) >= 20 and all(m.session_id == "bg" for m in running)
    assert running[-1].elapsed_s > 5.0 and running[-1].tools[0].samples > 100
    assert sc.stop().state == "stopped"
