"""/api/v1/recordings: start, stop and list the MCAP recordings (services/recording.py)."""

from __future__ import annotations

from fastapi import APIRouter, Depends
from pydantic import BaseModel, ConfigDict, Field

from ..services.recording import Recorder, RecordingRefused
from .auth import OPERATOR, VIEWER
from .deps import get_recorder
from .errors import Refusal, refusals

router = APIRouter(prefix="/api/v1/recordings", tags=["recordings"], responses=refusals(401, 403))


class RecordingBody(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str = Field(description="1–64 of A–Z a–z 0–9 _ . -; the files are <name>-0001.mcap, …")
    topics: list[str] | None = Field(None, description="groups: tracker, arms, scene, catheter, events, "
                                                        "commands (default: all)")


def _refused(error: RecordingRefused) -> Refusal:
    return Refusal(error.status, error.detail, field=error.field)


@router.post("", status_code=201, dependencies=[OPERATOR], responses=refusals(409, 422, 503))
async def start_recording(body: RecordingBody, recorder: Recorder = Depends(get_recorder)) -> dict:
    try:
        return recorder.start(body.name, body.topics)
    except RecordingRefused as error:
        raise _refused(error) from None


@router.get("", dependencies=[VIEWER])
async def list_recordings(recorder: Recorder = Depends(get_recorder)) -> list[dict]:
    return recorder.list()


@router.get("/{name}", dependencies=[VIEWER], responses=refusals(404))
async def get_recording(name: str, recorder: Recorder = Depends(get_recorder)) -> dict:
    try:
        return recorder.get(name)
    except RecordingRefused as error:
        raise _refused(error) from None


@router.delete("/{name}", dependencies=[OPERATOR], responses=refusals(404, 409))
async def stop_recording(name: str, recorder: Recorder = Depends(get_recorder)) -> dict:
    try:
        return await recorder.stop(name)
    except RecordingRefused as error:
        raise _refused(error) from None
