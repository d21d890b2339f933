"""Finished scenes of a long run, kept beside its output so that a killed run resumes scene by scene.

A dataset is written atomically at the end of a run (see :mod:`gptdriver.dataset.store`); until
then each finished scene is stored here::

    .OUT.scenes/
      run.json             what the run is (its settings and the schema version); another run's
                           scenes are never mixed in: a mismatch starts the store over
      scene-0003.parquet   the scene's frames (the dataset schema)
      scene-0003.json      what the run reports of the scene; written last, it marks the scene done

Every file is written beside itself and renamed into place, so a kill at any moment loses at most
the scenes in progress. The store is removed once the dataset is written.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Sequence
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from gptdriver.dataset.schema import SCHEMA_VERSION, frames_to_table, table_to_frames
from gptdriver.errors import DatasetError, GptDriverError
from gptdriver.frames.types import Frame
from gptdriver.io import atomic_output, write_json_atomically
from gptdriver.safejson import read as read_json

RUN_FILE = "run.json"


class SceneStore:
    """The finished scenes of the run that ``settings`` (a JSON-able dict) describes, writing ``out``."""

    def __init__(self, out: str | Path, settings: dict):
        out = Path(out)
        self.path = out.with_name(f".{out.name}.scenes")
        self.key = {"schema_version": SCHEMA_VERSION, "settings": json.loads(json.dumps(settings))}
        self.discarded = 0  # scenes of another run found here and removed
        try:
            if self.path.exists() and self._stored_key() != self.key:
                self.discarded = len(list(self.path.glob("scene-*.json")))
                shutil.rmtree(self.path)
            self.path.mkdir(parents=True, exist_ok=True)
            run_file = self.path / RUN_FILE
            if not run_file.exists():
                write_json_atomically(run_file, self.key, indent=1)
        except OSError as exc:
            raise DatasetError(f"cannot keep finished scenes in {self.path}: {exc.strerror or exc}") from None

    def _stored_key(self):
        try:
            return read_json(self.path / RUN_FILE, "scene store run file")
        except GptDriverError:
            return None  # unreadable: not ours to trust

    def _files(self, scene: int) -> tuple[Path, Path]:
        return self.path / f"scene-{scene:04d}.parquet", self.path / f"scene-{scene:04d}.json"

    def finished(self) -> dict[int, tuple[list[Frame], dict]]:
        """``{scene: (frames, report)}`` of every scene stored whole; a damaged one is dropped (and
        simulated again)."""
        scenes = {}
        for marker in sorted(self.path.glob("scene-*.json")):
            try:
                scene = int(marker.stem.split("-", 1)[1])
                record = read_json(marker, "scene report")
                count, report = record["frames"], record["report"]
                frames_file, _ = self._files(scene)
                frames = table_to_frames(pq.read_table(frames_file), where=str(frames_file)) if count else []
                if len(frames) != count or not isinstance(report, dict):
                    raise ValueError(f"{frames_file}: {len(frames)} frames, its report says {count}")
            except (GptDriverError, OSError, pa.ArrowException, ValueError, KeyError, TypeError):
                marker.unlink(missing_ok=True)  # damaged: simulated again
                continue
            scenes[scene] = (frames, report)
        return scenes

    def save(self, scene: int, frames: Sequence[Frame], report: dict) -> None:
        """Keep a finished scene: its frames, then the report that marks it done."""
        frames_file, marker = self._files(scene)
        try:
            if frames:
                with atomic_output(frames_file) as partial:
                    pq.write_table(frames_to_table(frames), partial, compression="zstd")
            record = {"frames": len(frames), "report": report}
            write_json_atomically(marker, record, indent=None)
            directory = os.open(self.path, os.O_RDONLY)
            try:
                os.fsync(directory)  # the renames survive a power loss
            finally:
                os.close(directory)
        except OSError as exc:
            raise DatasetError(f"cannot keep scene {scene} in {self.path}: {exc.strerror or exc}") from None

    def remove(self) -> None:
        shutil.rmtree(self.path, ignore_errors=True)
