"""The real server on a loopback port: kill -9 durability (of `python -m service` itself),
and a controller loop driving the pendulum through the HTTP API while the model learns
(servers forked from the preloaded service, `service.preloader`)."""

from __future__ import annotations

import asyncio
import http.client
import json
import sqlite3
import sys
import threading
import time
from pathlib import Path
from typing import Any
from unittest import mock

import numpy as np
import pytest

from service.aclient import AsyncSafetyClient
from service.client import Ack, SafetyClient, ServiceError
from service.testing import ServerProcess, load_script, make_checkpoint
from service.testing import pendulum_wire as transitions

TOKEN = "server-test-token"
ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("ck") / "base.safetensors"
    make_checkpoint(path, seed=1)
    return path


class Poster(threading.Thread):
    """Posts numbered batches forever; a failed batch is retried under the same id."""

    def __init__(self, url: str, size: int) -> None:
        super().__init__(daemon=True)
        self.url, self.size = url, size
        self.acked: dict[str, tuple[Ack, list[dict[str, Any]]]] = {}
        self.failures = 0
        self.stop_after: int | None = None
        self.lock = threading.Lock()

    def run(self) -> None:
        client = SafetyClient(self.url, token=TOKEN, timeout=5.0, retries=0)
        i = 0
        while self.stop_after is None or i < self.stop_after:
            batch_id, items = f"batch-{i:05d}", transitions(self.size, seed=i)
            while True:
                try:
                    ack = client.post_transitions(items, batch_id=batch_id)
                    break
                except (OSError, http.client.HTTPException, ServiceError):
                    self.failures += 1  # server down: same batch, same id, again
                    client.close()
                    time.sleep(0.05)
            with self.lock:
                self.acked[batch_id] = (ack, items)
            i += 1
        client.close()

    def count(self) -> int:
        with self.lock:
            return len(self.acked)


def test_kill_9_loses_nothing_acknowledged(checkpoint: Path, tmp_path: Path) -> None:
    env = {"SAFETY_ESTIMATOR_WRITE_TOKEN": TOKEN, "SAFETY_ESTIMATOR_PUBLISH_EVERY": "20"}
    data = tmp_path / "data"
    server = ServerProcess(checkpoint, data, env).start()
    poster = Poster(server.url, size=25)
    try:
        poster.start()
        deadline = time.monotonic() + 60
        with SafetyClient(server.url) as reader:
            while poster.count() < 15:  # queries are answered while transitions stream in
                assert len(reader.mask([0.05, 0.1], "Upright").mask) == 2
                assert time.monotonic() < deadline, server.log()
        server.kill()  # SIGKILL mid-stream: requests are in flight
        with poster.lock:
            acked_before_kill = dict(poster.acked)
        # The crashed server was `python -m service` itself; its successor is forked from
        # the preloaded service (the same `serve`, without paying the imports again).
        server = ServerProcess(checkpoint, data, env, port=server.port,
                               preloaded=True).start()
        poster.stop_after = len(acked_before_kill) + 10
        poster.join(60)
        assert not poster.is_alive()
        assert poster.failures > 0  # the kill really interrupted the stream

        with SafetyClient(server.url) as client:
            deadline = time.monotonic() + 60
            while (status := client.learner())["learner_seq"] < status["last_seq"]:
                assert time.monotonic() < deadline
                time.sleep(0.05)
            assert client.mask([0.05, 0.1], "Upright").model_version >= 1
    finally:
        server.stop()

    total = sum(ack.count for ack, _ in poster.acked.values())
    assert status["transitions_logged"] == total == 25 * len(poster.acked)
    assert status["last_seq"] == total
    with sqlite3.connect(data / "transitions.sqlite3") as db:
        assert db.execute("SELECT count(*), count(DISTINCT seq), min(seq), max(seq) "
                          "FROM transitions").fetchone() == (total, total, 1, total)
        for batch_id, (ack, items) in poster.acked.items():
            rows = db.execute("SELECT seq, state, action FROM transitions WHERE batch_id = ? "
                              "ORDER BY seq", (batch_id,)).fetchall()
            assert [r[0] for r in rows] == list(ack.seqs), batch_id  # exactly once, in place
            states = np.frombuffer(b"".join(r[1] for r in rows), "<f8").reshape(-1, 2)
            np.testing.assert_array_equal(states, [t["state"] for t in items])
            assert [r[2] for r in rows] == [t["action"] for t in items]
    assert set(acked_before_kill) <= set(poster.acked)
    for batch_id, (ack, _) in acked_before_kill.items():
        assert poster.acked[batch_id][0].seqs == ack.seqs


def load_controller_loop() -> Any:
    return load_script(ROOT / "examples" / "controller_loop.py")


def test_controller_loop_learns_while_queries_answer(checkpoint: Path, tmp_path: Path) -> None:
    loop = load_controller_loop()
    env = {"SAFETY_ESTIMATOR_WRITE_TOKEN": TOKEN, "SAFETY_ESTIMATOR_PUBLISH_EVERY": "5",
           "SAFETY_ESTIMATOR_UPDATES_PER_TRANSITION": "1"}
    with ServerProcess(checkpoint, tmp_path / "data", env, preloaded=True) as server, \
            SafetyClient(server.url, token=TOKEN) as client:
        stats = loop.run(client, steps=400, batch_size=20, seed=3, epsilon=0.3)
        deadline = time.monotonic() + 60
        while (learner := client.learner())["updates"] < 400:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        final = client.mask([0.0, 0.0], "Upright").model_version
        with client.stream() as ws:  # the same over WS /v1/stream
            assert ws.mask([0.0, 0.0], "Upright").model_version >= final
            ack = ws.post_transitions(transitions(5, seed=11), batch_id="ws-batch")
            assert (ack.count, ack.first_seq) == (5, 401)
            assert ws.post_transitions(transitions(5, seed=11), batch_id="ws-batch").duplicate
            with pytest.raises(ServiceError) as info:
                ws.mask([0.0], "Upright")
            assert info.value.status == 422
    assert stats.steps == 400 and len(stats.versions) == 400  # every query answered
    assert stats.versions == sorted(stats.versions)  # versions only move forward
    assert stats.versions[-1] > stats.versions[0] == 1  # published while the loop ran
    assert final >= 1 + 400 // 5
    assert learner["transitions_logged"] == 400 == sum(a.count for a in stats.acks)
    assert stats.episodes >= 1


def test_controller_loop_runs_of_other_seeds_share_no_episode_nor_a_training_start(
        checkpoint: Path, tmp_path: Path) -> None:
    """`--seed` gives a run episodes of its own. Before, the plant's env was reset with
    the bare seed (`reset(seed=s)` is `default_rng(s)`, the stream a training member of
    seed s draws its starts from, and the stream the policy explored by) and episode k
    with seed + 1 + k, so runs of neighbouring seeds drove the same episodes."""
    from trainer.envs.pendulum import VectorPendulum

    loop = load_controller_loop()
    real_reset = loop.InversePendulumEnv.reset
    starts: list[list[np.ndarray]] = []

    def reset(self: Any, **kwargs: Any) -> Any:
        obs, info = real_reset(self, **kwargs)
        starts[-1].append(np.array(obs))
        return obs, info

    with ServerProcess(checkpoint, tmp_path / "data", {"SAFETY_ESTIMATOR_WRITE_TOKEN": TOKEN},
                       preloaded=True) as server, \
            SafetyClient(server.url, token=TOKEN) as client, \
            mock.patch.object(loop.InversePendulumEnv, "reset", reset):
        for seed in (0, 1):
            starts.append([])
            stats = loop.run(client, steps=600, batch_size=50, seed=seed)
            assert stats.episodes >= 3  # at most 200 steps each: four starts or more
    first, second = (np.stack(s) for s in starts)
    shared = np.isclose(first[:, None], second[None]).all(axis=-1)
    assert not shared.any(), (f"runs of seeds 0 and 1 started {int(shared.any(axis=1).sum())} "
                              "episodes at the same states")
    trained = VectorPendulum(seeds=list(range(10))).states  # each member's first start
    for seed, run_starts in enumerate((first, second)):
        at = np.isclose(run_starts[:, None], trained[None]).all(axis=-1)
        assert not at.any(), f"the run of seed {seed} starts where a training member starts"


def test_controller_loop_goes_on_through_an_outage_and_posts_what_it_kept(
        checkpoint: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
        caplog: pytest.LogCaptureFixture) -> None:
    # The service goes down mid-run and comes back. Before, the loop raised at the first
    # mask it could not have (or the first post that failed), leaving the plant without a
    # controller and its batches lost: a loop next to a machine must go on, fail closed
    # while no mask comes, and post what it kept once the service is back.
    loop = load_controller_loop()
    server = ServerProcess(checkpoint, tmp_path / "data", {"SAFETY_ESTIMATOR_WRITE_TOKEN":
                                                            TOKEN}, preloaded=True)
    answers: dict[int, Any] = {}
    taken: list[int] = []

    def on_step(step: int, answer: Any) -> None:
        answers[step] = answer
        if step == 14:
            server.stop()  # down for steps 15..44: three full batches cannot be posted
        elif step == 44:
            server.start()  # back: the next full batch posts them, then itself

    real_step, real_safe_mode = loop.InversePendulumEnv.step, loop.safe_mode
    safe: dict[int, int] = {}  # step -> the safe mode's action

    def step(self: Any, action: int) -> Any:
        taken.append(action)
        return real_step(self, action)

    def safe_mode(theta: float, omega: float) -> int:
        safe[len(taken)] = real_safe_mode(theta, omega)
        return safe[len(taken)]

    with server, SafetyClient(server.url, token=TOKEN, retries=0) as client, \
            mock.patch.object(loop.InversePendulumEnv, "step", step), \
            mock.patch.object(loop, "safe_mode", safe_mode):
        stats = loop.run(client, steps=60, batch_size=10, seed=3, epsilon=0.5,
                         on_step=on_step)
        logged = client.learner()["transitions_logged"]
    assert stats.steps == 60 and stats.unmasked == 30
    outage = range(15, 45)
    assert all(answers[s] is None for s in outage)
    assert all(answers[s] is not None for s in set(range(60)) - set(outage))
    # Failed closed: no exploration (epsilon 0.5), no guess; the safe mode acted, alone.
    assert sorted(safe) == list(outage) and all(taken[s] == safe[s] for s in outage)
    assert not stats.unsent and stats.post_error is None and stats.dropped == 0
    assert logged == 60 == sum(a.count for a in stats.acks)
    assert len({a.batch_id for a in stats.acks}) == 6  # each batch once, under its id
    err = capsys.readouterr().err
    assert err.count("no mask from the service") == 1 and "masks again" in err
    # The outbox says each failed try (`trainer.outbox`, through logging: main puts it on
    # stderr).
    assert caplog.text.count("batch(es) kept to post again") == 3, caplog.text


def test_websocket_message_over_the_limit_is_named_and_the_session_goes_on(
        checkpoint: Path, tmp_path: Path) -> None:
    # Through the real uvicorn (TestClient has no frame cap): a message over
    # SAFETY_ESTIMATOR_MAX_BODY_BYTES gets the stream's 413, not a 1009 close.
    env = {"SAFETY_ESTIMATOR_WRITE_TOKEN": TOKEN, "SAFETY_ESTIMATOR_MAX_BODY_BYTES": "4096"}
    with ServerProcess(checkpoint, tmp_path / "data", env, preloaded=True) as server, \
            SafetyClient(server.url, token=TOKEN) as client, client.stream() as ws:
        with pytest.raises(ServiceError) as info:
            ws.post_transitions(transitions(40, seed=5))  # about 7 kB
        assert info.value.status == 413
        assert "4096 bytes" in str(info.value) and "MAX_BODY_BYTES" in str(info.value)
        assert ws.mask([0.0, 0.0], "Upright").model_version >= 1  # the same connection
        assert ws.post_transitions(transitions(5, seed=6)).count == 5
        if sys.platform.startswith("linux"):  # the learner thread alone runs nice 10
            nice = thread_niceness(server.proc.pid)
            assert list(nice.values()).count(10) == 1, nice
            assert nice[server.proc.pid] == 0  # the main thread: the event loop


def test_a_message_the_stream_is_closed_on_for_its_size_is_a_413_and_a_sink_splits_it(
        checkpoint: Path, tmp_path: Path) -> None:
    # Over twice SAFETY_ESTIMATOR_MAX_BODY_BYTES uvicorn closes the stream (1009) before the
    # app reads the message. The client raised that as ServiceUnreachable, an outage, so
    # SafetyMask's sink sent the same batch again at every full batch and stored nothing (a
    # hostile test: 5,900 steps, 0 transitions logged); it is the 413 it is, and the sink
    # splits it as it splits HTTP's.
    import gymnasium as gym

    from trainer import EstimatorSource, SafetyMask, load_estimator
    from trainer.outbox import too_large

    env_vars = {"SAFETY_ESTIMATOR_WRITE_TOKEN": TOKEN, "SAFETY_ESTIMATOR_MAX_BODY_BYTES": "4096"}
    with ServerProcess(checkpoint, tmp_path / "data", env_vars, preloaded=True) as server, \
            SafetyClient(server.url, token=TOKEN) as client, client.stream() as ws:
        with pytest.raises(ServiceError) as info:
            ws.post_transitions(transitions(80, seed=5), batch_id="too-big")  # about 14 kB
        assert info.value.status == 413 and too_large(info.value)
        assert "MAX_BODY_BYTES" in str(info.value) and info.value.batch_id == "too-big"
        assert ws.mask([0.0, 0.0], "Upright").model_version >= 1  # opened afresh
        env = SafetyMask(gym.make("safety_estimator/InversePendulum-v0"),
                         EstimatorSource(load_estimator(checkpoint)), sink=ws, batch_size=80)
        env.reset(seed=0)
        steps = 0
        while steps < 100:
            _, _, terminated, truncated, _ = env.step(0)
            steps += 1
            if terminated or truncated:
                env.reset()
        env.close()
        assert env.tracker.dropped == 0 and env.tracker.batch_size < 80
        assert client.learner()["transitions_logged"] == steps


def test_the_stream_client_reads_an_answer_as_large_as_the_http_client_does(
        checkpoint: Path, tmp_path: Path) -> None:
    # websockets' default cap of 1 MiB on a message the client receives: a masks answer
    # within the service's MAX_BATCH over it (states out of domain carry their reasons)
    # closed the stream (1009, ServiceUnreachable) at every ask, which HTTP answered; a
    # ServiceMaskSource over the stream could never get a mask for such a query.
    states = [[0.5, 0.0]] * 6000  # |theta| >= 0.35 at Upright: each answer says why
    env_vars = {"SAFETY_ESTIMATOR_MAX_BATCH": "6000"}
    with ServerProcess(checkpoint, tmp_path / "data", env_vars, preloaded=True) as server, \
            SafetyClient(server.url) as client, client.stream() as ws:
        over_http = client.masks(states, "Upright")
        assert len(json.dumps(over_http["reason"])) > 2**20
        over_ws = ws.masks(states, "Upright")
        assert over_ws["reason"] == over_http["reason"] and over_ws["out_of_domain"].all()


@pytest.mark.parametrize("limits", [{"SAFETY_ESTIMATOR_MAX_BATCH": "100"},  # a 422 too_long
                                    {"SAFETY_ESTIMATOR_MAX_BATCH": "100",  # a 413 first
                                     "SAFETY_ESTIMATOR_MAX_BODY_BYTES": "6000"}])
def test_a_mask_source_asks_a_service_with_smaller_limits_in_smaller_parts(
        checkpoint: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture,
        limits: dict[str, str]) -> None:
    # Before, ServiceMaskSource asked up to its max_states (the default MAX_BATCH, 4096)
    # states at a time whatever the service took: a service configured with a smaller
    # MAX_BATCH (or body limit) refused the query of every step of a vector env, over HTTP
    # and over the stream. Parts refused for their size are asked again in halves.
    import logging

    from service.shield import ServiceMaskSource
    from trainer import load_estimator

    states = np.random.default_rng(3).uniform([-0.3, -2.0], [0.3, 2.0], (300, 2))
    local = load_estimator(checkpoint).query(states, "Upright")
    with ServerProcess(checkpoint, tmp_path / "data", limits, preloaded=True) as server, \
            SafetyClient(server.url) as client, client.stream() as ws:
        for asked in (None, ws):
            source = ServiceMaskSource(client, stream=asked)
            with caplog.at_level(logging.WARNING, logger="service.shield"), \
                    mock.patch.object(source, "_model", wraps=source._model) as read:
                res = source.query(states, "Upright")
            assert read.call_count == 0  # a refusal for size says nothing of the model
            for field in ("safety", "mask", "fallback", "all_blocked"):
                np.testing.assert_array_equal(getattr(res, field), getattr(local, field))
            assert source.max_states <= 100  # and it stays so: the next query asks once
            assert "refused 300 states in one query for their size" in caplog.text
            caplog.clear()
            source.query(states, "Upright")
            assert "refused" not in caplog.text
        # A refusal that is not of the size is raised as before.
        with pytest.raises(ServiceError) as refused:
            ServiceMaskSource(client).query(states[:2], "Nowhere")
        assert refused.value.status == 422


def test_websocket_ids_no_client_can_read_back_are_refused_and_the_session_goes_on(
        checkpoint: Path, tmp_path: Path) -> None:
    # Through the real uvicorn: an id over 64 bits used to make the error reply itself
    # raise (orjson cannot write it), which dropped the connection without a close frame;
    # 2**64 came back as a float equal to the echo of 2**64 + 1.
    from websockets.sync.client import connect

    query = '"state": [0.1, 0.1], "location": "Upright"}'
    ids = [str(2**64 + 1), str(2**64), str(-(2**63) - 1), str(2**53), "1" + "0" * 399,
           "1e300"]
    with ServerProcess(checkpoint, tmp_path / "data", {}, preloaded=True) as server, \
            connect(f"ws://127.0.0.1:{server.port}/v1/stream", open_timeout=10) as ws:
        for raw_id in ids:
            for rest in ('"state": [0.1, NaN], "location": "Upright"}', query):
                ws.send('{"type": "mask", "id": ' + raw_id + ", " + rest)
                err = json.loads(ws.recv(timeout=10))
                assert err["type"] == "error" and err["status"] == 422, (raw_id, err)
                assert err["id"] is None and err["errors"][0]["loc"] == ["message", "id"]
                assert "2**53 - 1" in err["detail"], err
        for good_id in (2**53 - 1, -(2**53 - 1), "18446744073709551617"):  # echoed exactly
            ws.send('{"type": "mask", "id": ' + json.dumps(good_id) + ", " + query)
            reply = json.loads(ws.recv(timeout=10))
            assert reply["type"] == "mask" and reply["id"] == good_id, reply
            assert len(reply["mask"]) == 2
    assert "Traceback" not in server.log()


def test_a_stream_error_reply_that_cannot_be_written_is_the_internal_error() -> None:
    # An error reply is sent from the handler of the message's error, so one that raised
    # would drop the session: it becomes the 500 with id null (the session goes on).
    from service.routes.stream import INTERNAL_REPLY, _error_reply

    internal = json.loads(INTERNAL_REPLY)
    assert (internal["type"], internal["id"], internal["status"]) == ("error", None, 500)
    unwritable = [{"loc": ["body"], "msg": "bad", "type": "value_error", "input": object()}]
    assert _error_reply(3, 422, unwritable) == INTERNAL_REPLY
    reply = json.loads(_error_reply(3, 422, [{"loc": ["body"], "msg": "bad",
                                              "type": "value_error"}]))
    assert (reply["id"], reply["status"], reply["detail"]) == (3, 422, "body: bad")


def thread_niceness(pid: int) -> dict[int, int]:
    """Nice value of each thread of a process by thread id (Linux /proc)."""
    out = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
        out[int(task.name)] = int(fields[16])
    return out


def test_the_served_shield_is_the_python_shield_bit_for_bit(tmp_path: Path) -> None:
    # The bundled checkpoint (calibrated threshold and margin), served with default settings:
    # /v1/masks answers what load_estimator() answers, and its mask keeps shielded
    # controllers upright when every step is answered over HTTP.
    import gymnasium as gym

    from service.shield import ServiceMaskSource
    from trainer import default_checkpoint_path, load_checkpoint, load_estimator
    from trainer.closed_loop import edge_controller, shielded_rollouts
    from trainer.estimator import MaskResult
    from trainer.evaluation import closed_loop_setup
    from trainer.wrappers import EstimatorSource, SafetyMask

    est = load_estimator()
    ck_cal = load_checkpoint(default_checkpoint_path()).meta.calibration
    assert ck_cal is not None and ck_cal.passed  # calibrated, not the training threshold
    assert (est.threshold, est.margin) == (ck_cal.served_threshold, ck_cal.served_margin)
    server = ServerProcess(default_checkpoint_path(), tmp_path / "data",
                           preloaded=True).start()
    try:
        with SafetyClient(server.url) as client:
            model = client.model()
            assert (model["threshold"], model["margin"]) == (est.threshold, est.margin)
            assert model["calibration"]["passed"] and model["vouched"]
            rng = np.random.default_rng(0)
            states = rng.uniform([-0.4, -2.5], [0.4, 2.5], size=(20_000, 2)).astype(np.float32)
            for batch in np.array_split(states, 10):
                doc = client.masks(batch, "Upright")
                local = est.query(batch, "Upright")
                np.testing.assert_array_equal(doc["safety"].astype(np.float32).view(np.uint32),
                                              local.safety.view(np.uint32))
                np.testing.assert_array_equal(doc["mask"], local.mask)
                np.testing.assert_array_equal(doc["fallback"], local.fallback)
                assert doc["vouched"] is local.vouched is True  # the calibration passed
            # The mask sources of the wrappers: one location name for all states is a name.
            served = ServiceMaskSource(client).query(states[:3], "Upright")
            here = EstimatorSource(est).query(states[:3], "Upright")
            np.testing.assert_array_equal(served.mask, here.mask)
            np.testing.assert_array_equal(served.mask, est.query(states[:3], "Upright").mask)
            # Over the WebSocket: the same answers, split alike; the stream is what is asked
            # (closed for good, the source cannot ask).
            stream = client.stream()
            over_ws = ServiceMaskSource(client, max_states=1000, stream=stream)
            ws_res = over_ws.query(states[:2500], "Upright")
            http_res = ServiceMaskSource(client, max_states=1000).query(states[:2500], "Upright")
            for field in ("safety", "mask", "fallback", "all_blocked", "state_value"):
                np.testing.assert_array_equal(getattr(ws_res, field), getattr(http_res, field))
            stream.close()
            with pytest.raises(RuntimeError, match="was closed"):
                over_ws.query(states[:3], "Upright")
            # The wrapper over HTTP (its source's client holds a socket: the wrapper keeps
            # the source, it does not copy it).
            env = SafetyMask(gym.make("safety_estimator/InversePendulum-v0"),
                             ServiceMaskSource(client))
            obs, info = env.reset(seed=0)
            for _ in range(3):
                np.testing.assert_array_equal(info["action_mask"],
                                              est.query(obs, "Upright").permitted[0])
                obs, *_, info = env.step(int(np.flatnonzero(env.action_masks())[0]))
            env.close()

            # Single-state queries, 16 at a time over their own connections (so that they
            # coalesce into shared forward passes): each is the batch's answer for its state.
            async def singles(batch: np.ndarray) -> list[Any]:
                async with AsyncSafetyClient(server.url) as ac:
                    gate = asyncio.Semaphore(16)

                    async def one(s: np.ndarray) -> Any:
                        async with gate:
                            return await ac.mask(s.tolist(), "Upright")

                    return await asyncio.gather(*(one(s) for s in batch))

            batch = states[:400]
            local = est.query(batch, "Upright")
            for i, got in enumerate(asyncio.run(singles(batch))):
                assert np.float32(got.safety).view(np.uint32).tolist() == \
                    local.safety[i].view(np.uint32).tolist()
                assert got.mask == local.mask[i].tolist() and got.fallback == local.fallback[i]

            def over_http(s: np.ndarray, loc: np.ndarray, tau: float) -> MaskResult:
                d = client.masks(s, "Upright")
                return MaskResult(d["safety"].astype(np.float32), d["mask"].astype(np.int8),
                                  d["all_blocked"].astype(bool), d["fallback"].astype(np.int64),
                                  d["state_value"])

            system, _, _ = closed_loop_setup(est.spec)
            starts = system.sample_starts(100, np.random.default_rng(1))
            stats = shielded_rollouts(est, system, edge_controller, starts, est.threshold,
                                      np.random.default_rng(2), query=over_http)
            assert stats.falls == 0 and stats.mean_length == system.max_steps
    finally:
        server.stop()


@pytest.mark.parametrize("calibrated", [True, False])
def test_in_process_answers_and_warnings_say_vouched_as_the_service_does(
        checkpoint: Path, tmp_path: Path, calibrated: bool,
        caplog: pytest.LogCaptureFixture) -> None:
    # Before, `load_estimator().query` left `vouched` None: a controller in process (the
    # Gymnasium wrapper, examples/) got no word where the service, asked the same, said
    # `vouched: false`: a threshold of its own below the served one, a higher one that
    # blocks every action at a state the served one allows some at, a checkpoint nothing
    # vouches for (this module's, with no calibration record).
    import gymnasium as gym

    from service.shield import ServiceMaskSource
    from trainer import default_checkpoint_path, load_estimator
    from trainer.wrappers import EstimatorSource, SafetyMask

    path = default_checkpoint_path() if calibrated else checkpoint
    est = load_estimator(path)
    states = np.random.default_rng(3).uniform([-0.4, -2.5], [0.4, 2.5], (300, 2))
    served = est.threshold
    best = est.query(states, "Upright", -1.0).safety.max(axis=1)
    opened = np.flatnonzero(best > np.float32(served))  # the served mask allows some action
    if calibrated:
        assert served == 0.925 and len(opened) >= 2
        # The state opened least and one opened more: a threshold at the first's best
        # value blocks every action there (allowed iff Q > tau) and keeps the other's.
        shut, kept = (int(opened[i]) for i in np.argsort(best[opened])[[0, -1]])
        empties = float(best[shut])
        keeps = (served + empties) / 2
        assert np.float32(served) < np.float32(keeps) < np.float32(empties) < best[kept]
        says = {None: True, served: True, keeps: True, empties: False, served - 0.05: False,
                -1.0: False}
    else:
        assert served == 1.0 and len(opened) == 0  # every action blocked: nothing vouches
        shut = kept = 0
        says = {None: False, served: False, served - 0.05: False, -1.0: False}

    def warnings(source: type, *args: object, tau: float | None) -> list[str]:
        """What a mask source over this checkpoint warns of, from its start through
        queries whose answers change `vouched` (at `empties`), `where` left out."""
        caplog.clear()
        with caplog.at_level("WARNING", logger="trainer.wrappers"):
            src = source(*args, threshold=tau)
            for rows in ([kept], [shut], [kept], states):
                src.query(states[rows] if isinstance(rows, list) else rows, "Upright")
        return [r.getMessage().replace(f"the service at {server.url}", "the estimator")
                for r in caplog.records]

    server = ServerProcess(path, tmp_path / "data", preloaded=True).start()
    try:
        with SafetyClient(server.url) as client:
            model = client.model()
            assert (model["threshold"], model["vouched"]) == (served, calibrated)
            for tau, said in says.items():
                doc = client.masks(states, "Upright", tau)
                local = est.query(states, "Upright", tau)
                assert (doc["vouched"], local.vouched) == (said, said), tau
                np.testing.assert_array_equal(doc["safety"].astype(np.float32).view(np.uint32),
                                              local.safety.view(np.uint32))
                for i in (shut, kept):  # a single state: the coalesced route
                    one = est.query(states[i], "Upright", tau).vouched
                    assert client.mask(states[i].tolist(), "Upright", tau).vouched is one, (
                        tau, i)
                # The wrappers: the same warnings, and `info["vouched"]` at every step.
                here = warnings(EstimatorSource, est, tau=tau)
                there = warnings(ServiceMaskSource, client, tau=tau)
                assert here == there, (tau, here, there)
                assert bool(here) is not said, (tau, here)  # said where nothing vouches
                envs = [SafetyMask(gym.make("safety_estimator/InversePendulum-v0"), source)
                        for source in (EstimatorSource(est, tau),
                                       ServiceMaskSource(client, tau))]
                infos = [env.reset(seed=0)[1] for env in envs]
                for _ in range(3):
                    assert infos[0]["vouched"] is infos[1]["vouched"], tau
                    action = int(np.flatnonzero(envs[0].action_masks())[0])
                    infos = [env.step(action)[-1] for env in envs]
                for env in envs:
                    env.close()
    finally:
        server.stop()


def test_mask_queries_are_answered_while_a_batch_of_transitions_is_being_checked(
        checkpoint: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A batch's checks run off the event loop: a mask query sent while a batch is still
    being checked is answered at once, and the batch is stored when its check ends.

    The service runs in this process (uvicorn on a loopback port, in a thread) so that
    the check can be held open; with the check on the event loop the query would wait
    for it and time out here."""
    import uvicorn

    from service.app import create_app
    from service.settings import Settings
    from service.testing import free_port
    from service.validation import Validator
    from trainer.checkpoint import load_checkpoint

    entered, release = threading.Event(), threading.Event()
    check = Validator.transitions_json

    def held(self: Validator, body: bytes, batch_id: str | None) -> Any:
        entered.set()
        release.wait(30)
        return check(self, body, batch_id)

    monkeypatch.setattr(Validator, "transitions_json", held)
    port = free_port()
    app = create_app(Settings(checkpoint=checkpoint, data_dir=tmp_path / "data",
                              write_token=TOKEN, gc_freeze=False))
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_config=None,
                                           lifespan="on"))
    serving = threading.Thread(target=server.run, daemon=True)
    serving.start()
    url = f"http://127.0.0.1:{port}"
    posted: dict[str, Any] = {}
    try:
        assert wait_until_started(server)
        poster = threading.Thread(target=lambda: posted.update(ack=SafetyClient(
            url, token=TOKEN, timeout=60, retries=0).post_transitions(transitions(5))))
        poster.start()
        assert entered.wait(30)
        with SafetyClient(url, timeout=5, retries=0) as client:
            answer = client.mask([0.05, 0.1], "Upright")
        local = load_checkpoint(checkpoint).estimator().query(np.array([[0.05, 0.1]]), "Upright")
        assert answer.mask == local.mask[0].tolist()
        assert "ack" not in posted  # answered while the batch is still held
        release.set()
        poster.join(30)
        assert posted["ack"].count == 5
    finally:
        release.set()
        server.should_exit = True
        serving.join(30)


def wait_until_started(server: Any, timeout: float = 60.0) -> bool:
    deadline = time.monotonic() + timeout
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.02)
    return bool(server.started)


def test_a_stream_refused_at_its_handshake_says_why_as_the_http_routes_do(
        checkpoint: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A handshake the service refuses is answered with the problem an HTTP route answers
    (its status and detail), and a stream client acts on it as on that answer: a batch
    whose stream the service refuses "not now" (503, stopping) goes again under its id.

    Before, every refusal was a bare HTTP 403 (closed before accept): the client read a
    service that was stopping as "a read token is set: pass token=". In this process
    (uvicorn in a thread) so that the service can be caught stopping."""
    import uvicorn

    import service.routes.stream as stream_route
    from service.app import create_app
    from service.client import StreamClient
    from service.settings import Settings
    from service.testing import free_port

    port = free_port()
    app = create_app(Settings(checkpoint=checkpoint, data_dir=tmp_path / "data",
                              write_token=TOKEN, read_token="reader", gc_freeze=False))
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_config=None,
                                           lifespan="on"))
    serving = threading.Thread(target=server.run, daemon=True)
    serving.start()
    url = f"ws://127.0.0.1:{port}/v1/stream"
    try:
        assert wait_until_started(server)
        with pytest.raises(ServiceError) as no_token:
            StreamClient(url, timeout=10)
        assert no_token.value.status == 401, no_token.value
        assert "missing bearer token" in str(no_token.value.detail)

        svc, app.state.svc = app.state.svc, None  # as while the service stops
        try:
            with SafetyClient(f"http://127.0.0.1:{port}", token=TOKEN, retries=0) as http, \
                    pytest.raises(ServiceError) as http_refused:
                http.mask([0.1, 0.0], "Upright")
            with pytest.raises(ServiceError) as stopping:
                StreamClient(url, token=TOKEN, timeout=10)
        finally:
            app.state.svc = svc
        assert http_refused.value.status == 503
        assert stopping.value.status == 503, stopping.value
        assert str(http_refused.value.detail) in str(stopping.value.detail)
        assert "token" not in str(stopping.value)

        # Refused "not now" once as the stream is opened again: the batch goes again.
        real, refusals = stream_route.running, []

        def stopping_once(state: Any) -> Any:
            if refusals:
                return real(state)
            refusals.append(state.svc)
            state.svc = None
            try:
                return real(state)
            finally:
                state.svc = refusals[0]

        with StreamClient(url, token=TOKEN, timeout=30, backoff_s=0.01) as stream:
            stream._drop()  # the connection gone (a restart): the next call opens it afresh
            monkeypatch.setattr(stream_route, "running", stopping_once)
            ack = stream.post_transitions(transitions(3), "refused-once")
            assert ack.count == 3 and ack.batch_id == "refused-once" and len(refusals) == 1
    finally:
        server.should_exit = True
        serving.join(30)
