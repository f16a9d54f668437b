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
