"""Drives a running seesay with the client openapi-python-client generated from its
API document: create a run (multipart), wait for it, get it, list it, fetch a picture.

Usage: drive.py BASE_URL IMAGES_DIR, with the generated package `seesay_client`
importable; IMAGES_DIR holds frame_N.png and depth_N.png. Exits non-zero on any
answer that is not the expected one.
"""

import sys
from pathlib import Path

from seesay_client import Client
from seesay_client.api.runs import create_run, get_artifact, get_run, list_runs
from seesay_client.models import CreateRunMultipart, Run, RunList, RunOptions
from seesay_client.types import File


def main(base_url: str, images: Path) -> None:
    client = Client(base_url=base_url, raise_on_unexpected_status=True)

    def files(prefix: str) -> list[File]:
        paths = sorted(images.glob(f"{prefix}_*.png"))
        assert paths, f"no {prefix}_*.png in {images}"
        return [File(payload=p.read_bytes(), file_name=p.name, mime_type="image/png") for p in paths]

    options = RunOptions.from_dict({"method": "gradient", "radius_px": 6, "labels": {"drone_id": "generated"}})
    body = CreateRunMultipart(frame=files("frame"), depth=files("depth"), options=options)
    created = create_run.sync_detailed(client=client, body=body)
    assert created.status_code in (200, 202), (created.status_code, created.content)
    assert isinstance(created.parsed, Run), created.parsed
    run_id = created.parsed.id

    waited = get_run.sync(client=client, id=run_id, wait=30)
    assert isinstance(waited, Run), waited
    assert waited.status.value == "succeeded", waited.to_dict()

    run = get_run.sync(client=client, id=run_id)
    assert isinstance(run, Run) and run.id == run_id, run
    assert run.result is not None and run.result.method.value == "gradient", run.to_dict()

    listed = list_runs.sync(client=client, label=["drone_id:generated"], limit=10)
    assert isinstance(listed, RunList), listed
    assert [r.id for r in listed.runs] == [run_id], listed.to_dict()

    picture = get_artifact.sync_detailed(client=client, id=run_id, name="ranked_overlay")
    assert picture.status_code == 200, (picture.status_code, picture.content)
    assert picture.content.startswith(b"\x89PNG\r\n\x1a\n"), picture.content[:16]
    print(f"run {run_id}: created, waited, read, listed, picture of {len(picture.content)} bytes")


if __name__ == "__main__":
    main(sys.argv[1], Path(sys.argv[2]))
