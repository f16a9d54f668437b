"""The OpenAPI is the loaded system's: state length, location and action enums, examples."""

from __future__ import annotations

from pathlib import Path

from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings
from trainer.cli import main as trainer_main


def test_the_schema_is_generated_from_the_loaded_system(tmp_path: Path) -> None:
    ck = tmp_path / "tank0.safetensors"
    assert trainer_main(["init", "--system", "tank", "--out", str(ck)]) == 0
    app = create_app(Settings(data_dir=tmp_path / "data", checkpoint=ck))
    with TestClient(app) as client:
        doc = client.get("/openapi.json").json()
        comps = doc["components"]["schemas"]
        q = comps["MaskQuery"]["properties"]
        assert q["state"]["minItems"] == q["state"]["maxItems"] == 2
        assert q["location"]["enum"] == ["Normal", "Failed"]
        t = comps["TransitionIn"]["properties"]
        assert t["action"]["anyOf"][1]["enum"] == ["close", "hold", "open"]
        assert t["action"]["anyOf"][0]["maximum"] == 2
        assert comps["MaskResult"]["properties"]["mask"]["maxItems"] == 3
        assert "tank" in doc["info"]["description"]
        # The examples are valid on this system: the service answers them.
        example = {"state": q["state"]["examples"][0], "location": q["location"]["examples"][0]}
        r = client.post("/v1/mask", json=example)
        assert r.status_code == 200, r.text
        assert len(r.json()["mask"]) == 3 and not r.json().get("out_of_domain")
        assert client.get("/v1/model").json()["spec"]["name"] == "tank"


def test_with_reads_behind_a_token_the_schema_names_no_system(tmp_path: Path) -> None:
    # /openapi.json and /docs stay open (a browser cannot send the token), so the document
    # must not tell a caller without it what GET /v1/model refuses to: the system's names.
    ck = tmp_path / "tank0.safetensors"
    assert trainer_main(["init", "--system", "tank", "--out", str(ck)]) == 0
    app = create_app(Settings(data_dir=tmp_path / "data", checkpoint=ck, read_token="reader"))
    with TestClient(app) as client:
        assert client.get("/v1/model").status_code == 401
        r = client.get("/openapi.json")
        assert r.status_code == 200 and client.get("/docs").status_code == 200
        text = r.text
        for name in ("tank", "Normal", "Failed", "level", "close", "hold"):
            assert f'"{name}"' not in text and f"**{name}**" not in text, name
        q = r.json()["components"]["schemas"]["MaskQuery"]["properties"]
        assert "enum" not in q["location"] and "maxItems" not in q["state"]


def test_the_schema_declares_the_batch_limits_the_service_enforces(tmp_path: Path) -> None:
    from service.testing import WRITE_TOKEN, make_checkpoint, pendulum_wire

    ck = make_checkpoint(tmp_path / "ck.safetensors", vouched=True).path
    app = create_app(Settings(data_dir=tmp_path / "data", checkpoint=ck, max_batch=8,
                              max_transitions_per_batch=3, write_token=WRITE_TOKEN,
                              gc_freeze=False))
    auth = {"Authorization": f"Bearer {WRITE_TOKEN}"}
    with TestClient(app) as client:
        doc = client.get("/openapi.json").json()
        comps = doc["components"]["schemas"]
        states = comps["MasksQuery"]["properties"]["states"]
        assert (states["minItems"], states["maxItems"]) == (1, 8)
        batch = comps["TransitionBatchIn"]["properties"]["transitions"]
        assert (batch["minItems"], batch["maxItems"]) == (1, 3)
        body = doc["paths"]["/v1/transitions"]["post"]["requestBody"]["content"]
        array = next(f for f in body["application/json"]["schema"]["oneOf"]
                     if f.get("type") == "array")
        assert (array["minItems"], array["maxItems"]) == (1, 3)
        # What the document declares is what the service does, at both ends.
        for n, status in ((8, 200), (9, 422)):
            r = client.post("/v1/masks", json={"states": [[0.0, 0.0]] * n, "location": "Upright"})
            assert r.status_code == status, r.text
        for n, status in ((3, 200), (4, 422), (0, 422)):
            r = client.post("/v1/transitions", json=pendulum_wire(n) if n else [], headers=auth)
            assert r.status_code == status, r.text
