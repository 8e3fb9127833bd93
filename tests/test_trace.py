"""Event traces: written while the line runs, read back to the episode's own statistics, drawn
as a Gantt chart and a replay page; their one-line errors."""

from __future__ import annotations

import io
import json
import math
import tracemalloc
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from gantry_sb3.cli.app import app
from gantry_sb3.cli.replay import replay_data
from gantry_sb3.config.files import preset_names
from gantry_sb3.config.run import load_run_config
from gantry_sb3.learning.rundir import RunDirectory
from gantry_sb3.learning.trainer import Trainer
from gantry_sb3.sim import (
    FifoController,
    HeuristicController,
    LineBackend,
    RandomController,
    make_line,
    run_episode,
)
from gantry_sb3.sim.planner import RolloutPlanner
from gantry_sb3.sim.trace import (
    FORMAT,
    TraceError,
    TraceReader,
    TraceWriter,
    read_timeline,
    record_episode,
    trace_stats,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
runner = CliRunner()
CONTROLLERS = {
    "fifo": lambda seed: FifoController(),
    "heuristic": lambda seed: HeuristicController(),
    "random": lambda seed: RandomController(seed),
}


def invoke(*args: str | Path) -> tuple[int, str, str]:
    res = runner.invoke(app, [str(a) for a in args])
    return res.exit_code, res.stdout, res.stderr


def one_line_error(code: int, err: str, *needles: str) -> None:
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])


def line_of(preset: str, seed: int = 0) -> LineBackend:
    return make_line(load_run_config(preset).line, seed)


def events(path: Path) -> list[dict[str, Any]]:
    return [json.loads(text) for text in path.read_text().splitlines()]


# ---- the trace is the episode --------------------------------------------------------------
@pytest.mark.parametrize("policy", list(CONTROLLERS))
@pytest.mark.parametrize("preset", preset_names())
def test_trace_replays_to_the_episodes_statistics(preset: str, policy: str, tmp_path: Path) -> None:
    seed, until = 7, 3600.0
    path = tmp_path / "t.jsonl"
    traced = record_episode(line_of(preset), CONTROLLERS[policy](seed), until, path, seed)
    untraced_line = line_of(preset)
    untraced_line.reset(seed)
    untraced = run_episode(untraced_line, CONTROLLERS[policy](seed), until)
    assert traced == untraced  # watching the line does not change it
    assert trace_stats(path) == traced  # every field: counts, blocked seconds, delivery times


def test_trace_of_the_planner_leaves_out_its_look_ahead_forks(tmp_path: Path) -> None:
    """The planner clones the line at every decision; the clones must not write to the trace."""
    path = tmp_path / "t.jsonl"
    line = line_of("exp5-failures-restricted")
    stats = record_episode(line, RolloutPlanner(horizon=20.0, samples=1, seed=3), 300.0, path, 3)
    assert trace_stats(path) == stats
    assert line.trace is None and line.clone().trace is None  # type: ignore[attr-defined]


def test_trace_covers_failures_blocks_and_no_ops(tmp_path: Path) -> None:
    """The schema's rarer events occur and read back: failures, repairs, blocks, invalid actions."""
    path = tmp_path / "t.jsonl"
    record_episode(line_of("exp5-failures-all-stations"), HeuristicController(), 3600.0, path, 1)
    evs = events(path)
    kinds = {e["ev"] for e in evs}
    assert kinds == {
        "header",
        "action",
        "move",
        "block",
        "unblock",
        "machine",
        "arrival",
        "episode_end",
    }
    causes = {e["cause"] for e in evs if e["ev"] == "machine"}
    assert causes == {"loaded", "unloaded", "processed", "failed", "repaired"}
    assert evs[0]["format"] == FORMAT and evs[-1]["ev"] == "episode_end"
    times = [e["t"] for e in evs]
    assert times == sorted(times)

    class Unloader:
        """Unloads with an empty gripper: a no-op every time."""

        def reset(self, line: LineBackend) -> None:
            pass

        def decide(self, line: LineBackend, loader: int) -> int:
            return line.actions.unload

    noop_path = tmp_path / "n.jsonl"
    stats = record_episode(line_of("exp2-restricted"), Unloader(), 61.0, noop_path, 1)
    actions = [e for e in events(noop_path) if e["ev"] == "action"]
    assert len(actions) == sum(stats.invalid) > 0 and all(not e["valid"] for e in actions)
    running = [e for e in actions if e["outcome"] == "running"]
    assert 0 < len(running) <= 2 and all(e["t"] == 61.0 and e["at"] is None for e in running)
    assert all(e["outcome"] == "invalid" for e in actions if e not in running)
    assert trace_stats(noop_path) == stats
    path2 = tmp_path / "h.jsonl"
    stats2 = record_episode(line_of("exp1-all-stations"), HeuristicController(), 3600.0, path2, 0)
    blocks = [e for e in events(path2) if e["ev"] == "block"]
    assert blocks and sum(stats2.blocked_time) > 0
    actions = [e for e in events(path2) if e["ev"] == "action"]
    # The blocked seconds of the actions add up to the loaders' blocked time.
    for i, total in enumerate(stats2.blocked_time):
        assert math.isclose(
            sum(e["blocked"] for e in actions if e["loader"] == i), total, abs_tol=1e-6
        )
    assert all(e["start"] <= e["t"] for e in actions)


def test_an_eight_hour_trace_is_streamed(tmp_path: Path) -> None:
    """The writer writes each event as it happens and keeps no list of them: the file is on disk
    while the episode runs, and the traced episode needs no more memory than the untraced one."""
    until = 8 * 3600.0
    path = tmp_path / "long.jsonl"

    class Watch:
        """FIFO, looking at the trace file on disk half-way through the episode."""

        def __init__(self) -> None:
            self.fifo = FifoController()
            self.size_at_half: int | None = None

        def reset(self, line: LineBackend) -> None:
            self.fifo.reset(line)

        def decide(self, line: LineBackend, loader: int) -> int:
            if self.size_at_half is None and line.time >= until / 2:
                self.size_at_half = path.stat().st_size
            return self.fifo.decide(line, loader)

    def peak(line: LineBackend, controller: Any) -> int:
        line.reset(0)
        tracemalloc.start()
        try:
            run_episode(line, controller, until)
            return tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()

    line = line_of("exp2-restricted")
    watch = Watch()
    with open(path, "w", encoding="utf-8") as f:
        line.reset(0)
        writer = TraceWriter(f, line)
        line.trace = writer  # type: ignore[attr-defined]
        traced_peak = peak(line, watch)
        writer.close(line.time)
    line.trace = None  # type: ignore[attr-defined]
    untraced_peak = peak(line, FifoController())
    size = path.stat().st_size
    assert size > 5_000_000  # ~70,000 events
    assert watch.size_at_half is not None and 0.3 * size < watch.size_at_half < 0.7 * size
    assert traced_peak - untraced_peak < 1_000_000, (traced_peak, untraced_peak)
    assert trace_stats(path) == line.stats()


def test_the_writer_holds_no_events() -> None:
    """Everything the writer keeps is sized by the layout (loaders, stations, a few recent
    times), not by the number of events written."""
    line = line_of("three-loaders-4x2")
    line.reset(0)
    sink = io.StringIO()
    writer = TraceWriter(sink, line)
    line.trace = writer  # type: ignore[attr-defined]
    run_episode(line, HeuristicController(), 4 * 3600.0)
    writer.close(line.time)
    n_events = sink.getvalue().count("\n")
    assert n_events > 30_000
    layout_size = line.n_loaders + line.n_stations
    for name in TraceWriter.__slots__:
        value = getattr(writer, name)
        if isinstance(value, (list, tuple, dict, set)):
            assert len(value) <= max(256, 2 * layout_size * line.actions.n), (name, len(value))


# ---- reading: every problem is named --------------------------------------------------------
@pytest.fixture(scope="module")
def good_trace(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("trace") / "good.jsonl"
    record_episode(line_of("exp2-restricted"), FifoController(), 600.0, path, 0, policy="fifo")
    return path


def garbled(good: Path, tmp_path: Path, name: str) -> Path:
    lines = good.read_text().splitlines(keepends=True)
    out = tmp_path / f"{name}.jsonl"
    if name == "empty":
        text = ""
    elif name == "not-json":
        text = "".join(lines[:5]) + "{not json\n" + "".join(lines[5:])
    elif name == "no-header":
        text = "".join(lines[1:])
    elif name == "cut-short":
        text = "".join(lines[: len(lines) // 2])
    elif name == "unknown-event":
        t = json.loads(lines[2])["t"]
        text = "".join(lines[:3]) + f'{{"t":{t},"ev":"teleport"}}\n' + "".join(lines[3:])
    elif name == "loader-out-of-range":
        text = (
            "".join(lines[:3]) + lines[3].replace('"loader":', '"loader":9', 1) + "".join(lines[4:])
        )
    elif name == "time-goes-back":
        text = "".join(lines[:-1]) + '{"t":0.0,"ev":"arrival","part":999}\n' + lines[-1]
    elif name == "binary":
        out.write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff\xfe")
        return out
    else:
        raise AssertionError(name)
    out.write_text(text)
    return out


BAD = {
    "empty": "is empty",
    "not-json": "line 6: is not JSON",
    "no-header": "is not a gantry-sb3-trace file",
    "cut-short": "without its episode_end line",
    "unknown-event": "unknown event type 'teleport'",
    "loader-out-of-range": "out of range",
    "time-goes-back": "time goes back",
    "binary": "",
}


@pytest.mark.parametrize("name", list(BAD))
def test_a_garbled_trace_is_refused_with_its_reason(
    good_trace: Path, tmp_path: Path, name: str
) -> None:
    path = garbled(good_trace, tmp_path, name)
    with pytest.raises(TraceError, match="trace ") as exc:
        trace_stats(path)
    assert BAD[name] in str(exc.value)
    assert str(path) in str(exc.value)
    for command in (("plot", "--gantt", path), ("replay", path, "-o", tmp_path / "r.html")):
        code, _, err = invoke(*command)
        one_line_error(code, err, str(path))
    assert not (tmp_path / "r.html").exists() and not list(tmp_path.glob("*.png"))


def test_a_missing_trace_is_one_line(tmp_path: Path) -> None:
    missing = tmp_path / "nope.jsonl"
    with pytest.raises(TraceError, match="does not exist"):
        TraceReader(missing)
    for command in (("plot", "--gantt", missing), ("replay", missing)):
        code, _, err = invoke(*command)
        one_line_error(code, err, "does not exist", str(missing))


def test_gantt_window_errors(good_trace: Path, tmp_path: Path) -> None:
    out = tmp_path / "g.png"
    cases = [
        (("--from", "300", "--to", "300"), "--from 300 must be before --to 300"),
        (("--from", "400", "--to", "100"), "must be before"),
        (("--from", "-5"), "--from must be a finite number of seconds >= 0"),
        (("--to", "nan"), "--to must be a finite number"),
        (("--from", "600"), "is not before the end of"),
    ]
    for args, message in cases:
        code, _, err = invoke("plot", "--gantt", good_trace, *args, "-o", out)
        one_line_error(code, err, message)
    code, _, err = invoke("plot", "--gantt", good_trace, "-o", tmp_path / "g.svg")
    one_line_error(code, err, "PNG")
    code, _, err = invoke("plot", "--gantt", good_trace, "-o", tmp_path / "no" / "g.png")
    one_line_error(code, err, "no directory")
    code, _, err = invoke("plot", tmp_path, "--from", "10")
    one_line_error(code, err, "give --gantt too")
    assert not out.exists()


def test_simulate_trace_errors_change_nothing(tmp_path: Path) -> None:
    code, _, err = invoke(
        "simulate", "--episodes", "1", "--hours", "0.1", "--trace", tmp_path / "x" / "t.jsonl"
    )
    one_line_error(code, err, "no directory")
    code, _, err = invoke("simulate", "--episodes", "1", "--hours", "0.1", "--trace", tmp_path)
    one_line_error(code, err, "is a directory")
    assert list(tmp_path.iterdir()) == []
    code, _, err = invoke("replay", tmp_path / "t.jsonl", "--speed", "0")
    one_line_error(code, err, "--speed")


# ---- the commands ----------------------------------------------------------------------------
def test_simulate_trace_is_its_first_episode(tmp_path: Path) -> None:
    path = tmp_path / "t.jsonl"
    code, out, err = invoke(
        "simulate", "-p", "exp5-failures-restricted", "--policy", "heuristic", "--episodes", "1",
        "--hours", "0.5", "--seed", "4", "--trace", path, "--json",
    )  # fmt: skip
    assert code == 0, err
    result = json.loads(out)
    stats = trace_stats(path)
    assert result["trace"] == str(path)
    assert stats.throughput_per_hour == result["throughput_per_hour"]["mean"]
    assert stats.actions_per_hour == result["actions_per_hour"]
    assert stats.blocked_time == result["blocked_seconds_per_episode"]
    header = TraceReader(path).header
    assert header.seed == 4 and header.until == 1800.0
    assert (
        header.meta["policy"] == "heuristic" and header.meta["source"] == "exp5-failures-restricted"
    )
    assert not list(tmp_path.glob(".*tmp*"))  # the temporary name is gone


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    over = {
        "env": {"episode_minutes": 2.0},
        "agent": {"learning_starts": 100, "buffer_size": 5_000},
        "training": {"episodes": 3, "best_window": 2},
    }
    run = RunDirectory(tmp_path_factory.mktemp("run") / "run")
    run.create()
    Trainer(load_run_config("exp2-restricted", overrides=over), run).run()
    return run.root


def test_evaluate_trace_is_the_models_first_episode(tiny_run: Path, tmp_path: Path) -> None:
    path = tmp_path / "learned.jsonl"
    code, out, err = invoke(
        "evaluate", tiny_run, "--episodes", "2", "--hours", "0.2", "--seed", "5", "--trace", path, "--json"
    )  # fmt: skip
    assert code == 0, err
    result = json.loads(out)
    assert result["trace"] == str(path)
    stats = trace_stats(path)
    assert TraceReader(path).header.seed == 5
    # The evaluation's first episode: the two-episode means cannot tell, so replay it here.
    from gantry_sb3.learning.evaluation import evaluate_models, load_agent

    cfg = load_run_config(config=tiny_run / "config.yaml")
    models = [load_agent(tiny_run / f"agent_{i}" / "best.zip") for i in range(2)]
    first = evaluate_models(models, cfg.line, cfg.env, episodes=1, hours=0.2, seed=5).episodes[0]
    assert stats == first


def test_gantt_and_replay_on_a_trace_of_every_preset(tmp_path: Path) -> None:
    for preset in preset_names():
        trace = tmp_path / f"{preset}.jsonl"
        record_episode(
            line_of(preset, 2), HeuristicController(), 900.0, trace, 2, policy="heuristic"
        )
        png = tmp_path / f"{preset}.png"
        code, out, err = invoke(
            "plot", "--gantt", trace, trace, "--from", "300", "--to", "420", "-o", png
        )
        assert code == 0, (preset, err)
        assert png.read_bytes()[:8] == PNG_MAGIC and f"wrote {png}" in out
        page = tmp_path / f"{preset}.html"
        code, out, err = invoke("replay", trace, "-o", page)
        assert code == 0, (preset, err)
        text = page.read_text()
        assert "http://" not in text.replace("http://www.w3.org/2000/svg", "")  # no network
        assert "https://" not in text and "<script src" not in text
        data = json.loads(text.split('id="trace-data">', 1)[1].split("</script>", 1)[0])
        header = TraceReader(trace).header
        assert [s["name"] for s in data["stations"]] == header.stations
        assert len(data["loaders"]) == header.n_loaders
        assert len(data["deliveries"]) == trace_stats(trace).finished
    # Default output names: beside the trace.
    code, _, err = invoke("plot", "--gantt", tmp_path / "exp2-restricted.jsonl")
    assert code == 0, err
    assert (tmp_path / "exp2-restricted.gantt.png").read_bytes()[:8] == PNG_MAGIC


def test_timeline_window_is_clipped_and_complete(good_trace: Path) -> None:
    stats = trace_stats(good_trace)
    tl = read_timeline(good_trace, 200.0, 400.0)
    assert tl.start == 200.0 and tl.end == 400.0
    for lt in tl.loaders:
        assert lt.actions and all(200.0 <= t0 <= t1 <= 400.0 for t0, t1, _, _ in lt.actions)
        # The window is covered by actions without gaps but the instants between them.
        assert lt.actions[0][0] == 200.0 and lt.actions[-1][1] == 400.0
        for (_, end, _, _), (start, _, _, _) in zip(lt.actions, lt.actions[1:], strict=False):
            assert start == end
    assert tl.deliveries == [d for d in stats.deliveries if 200.0 <= d <= 400.0]
    for spans in tl.machines.values():
        assert all(200.0 <= t0 < t1 <= 400.0 for t0, t1, _ in spans)
    whole = read_timeline(good_trace)
    assert whole.end == whole.episode_end == 600.0 and whole.delivered_total == stats.finished


def test_replay_positions_follow_the_moves(good_trace: Path) -> None:
    """Each motion starts where the loader stands (the page interpolates between them)."""
    data = replay_data(read_timeline(good_trace))
    for loader in data["loaders"]:
        at = loader["start"]
        for depart, arrive, frm, to in loader["moves"]:
            assert frm == at and arrive >= depart
            at = to
