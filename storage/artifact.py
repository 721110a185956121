"""What a stage run hands back: content-addressed artifacts and the run's result.

Plain values with no behaviour, so the store, the catalog and the runner can all name them
without importing one another.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class Artifact:
    artifact_id: str  # sha256 of the content
    path: Path
    kind: str = "file"
    name: str = ""


@dataclass
class StageResult:
    stage: str
    run_id: str
    status: str  # ok | cached
    outputs: dict[str, Artifact]
    metrics: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def cached(self) -> bool:
        return self.status == "cached"
