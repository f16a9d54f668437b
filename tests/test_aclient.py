"""The asyncio client against the real server: the same answers as the sync client."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from service.aclient import AsyncSafetyClient
from service.client import SafetyClient, ServiceError, transition
from service.testing import ServerProcess, make_checkpoint

TOKEN = "aclient-test-token"


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory):  # noqa: ANN201
    root = tmp_path_factory.mktemp("aclient")
    ck = make_checkpoint(root / "ck.safetensors", seed=3, vouched=True).path  # serves -0.8
    proc = ServerProcess(ck, root / "data", env={"SAFETY_ESTIMATOR_WRITE_TOKEN": TOKEN},
                         preloaded=True).start()
    yield proc
    proc.stop()


def test_async_client_answers_as_the_sync_client(server: ServerProcess) -> None:
    states = np.random.default_rng(0).uniform(-0.3, 0.3, size=(50, 2))

    async def go() -> tuple:
        async with AsyncSafetyClient(server.url, token=TOKEN) as c:
            assert await c.ready()
            one, many = await asyncio.gather(c.mask([0.1, -0.2], "Upright"),
                                             c.masks(states, "Upright"))
            ack = await c.post_transitions(
                [transition([0.1, 0.0], "Upright", 1, [0.1, 0.05], "Upright")],
                batch_id="async-batch-1")
            again = await c.post_transitions(
                [transition([0.1, 0.0], "Upright", 1, [0.1, 0.05], "Upright")],
                batch_id="async-batch-1")
            with pytest.raises(ServiceError) as bad:
                await c.mask([0.1], "Upright")
            return one, many, ack, again, bad.value.status, await c.model()

    one, many, ack, again, status, model = asyncio.run(go())
    with SafetyClient(server.url) as sync:
        assert sync.mask([0.1, -0.2], "Upright") == one
        ref = sync.masks(states, "Upright")
    np.testing.assert_array_equal(many["safety"], ref["safety"])
    np.testing.assert_array_equal(many["mask"], ref["mask"])
    assert ack.count == 1 and again.duplicate and again.first_seq == ack.first_seq  # stored once
    assert status == 422
    assert model["system"] == "inverse_pendulum"


def test_both_clients_say_when_the_model_cannot_vouch_for_a_state(server: ServerProcess) -> None:
    # An out-of-domain answer blocks every action, as an unsafe one does; what tells them
    # apart for a controller is `out_of_domain` and its reason, so every client carries them.
    async def go() -> tuple:
        async with AsyncSafetyClient(server.url, token=TOKEN) as c:
            return await c.mask([0.1, -0.2], "Fallen"), await c.masks(
                [[0.1, -0.2], [0.1, -0.2]], ["Upright", "Fallen"])

    fallen_async, many_async = asyncio.run(go())
    with SafetyClient(server.url, token=TOKEN) as sync:
        fallen = sync.mask([0.1, -0.2], "Fallen")
        inside = sync.mask([0.1, -0.2], "Upright")
        many = sync.masks([[0.1, -0.2], [0.1, -0.2]], ["Upright", "Fallen"])
        with sync.stream() as ws:
            streamed = ws.mask([0.1, -0.2], "Fallen")
    assert fallen.out_of_domain and fallen.all_blocked and not any(fallen.mask)
    assert fallen.reason is not None and fallen.reason.startswith("location_unsafe"), fallen
    assert fallen.choose(preferred=1) == fallen.fallback
    assert streamed == fallen_async == fallen
    assert not inside.out_of_domain and inside.reason is None
    for answer in (many, many_async):
        np.testing.assert_array_equal(answer["out_of_domain"], [False, True])
        assert answer["reason"][0] is None and answer["reason"][1].startswith("location_unsafe")
