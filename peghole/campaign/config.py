"""The campaign's configuration: which trial kind, how many trials, which seeds, and the trial's
own config (validated against the kind's pydantic model, so unknown keys and out-of-range values
are rejected with their full path, e.g. ``trial.scene.max_ofset_m``).

YAML::

    kind: arm             # a cell of peghole.cell.registry, or probe
    trials: 35
    seed: 0               # trial i runs with seed + i (the seed `peghole localize --seed` takes)
    threads_per_trial: 1  # CPUs per trial; 1 makes results bit-identical on every machine
    trial_timeout_s: null # a trial running longer is killed and reported
    trial:                # the kind's config (LocalizeJob for `localize`); its `seed` is set per trial
      scene: {workpiece: plate}
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator


class CampaignConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    kind: str = Field("arm", description="trial kind: a cell of peghole.cell.registry (arm, insert, gantry, plug, "
                      "localize) or probe")
    trials: int = Field(35, ge=1, le=100_000, description="number of trials")
    seed: int = Field(0, ge=0, description="trial i runs with seed + i")
    threads_per_trial: int = Field(1, ge=1, le=256, description="CPUs a trial may use; results are bit-identical only for 1")
    trial_timeout_s: float | None = Field(None, gt=0, description="a trial running longer is killed and reported")
    trial: dict[str, Any] = Field(default_factory=dict, description="the trial kind's config")

    @model_validator(mode="after")
    def _check_trial(self) -> "CampaignConfig":
        from peghole.campaign.trials import TRIALS

        if self.kind not in TRIALS:
            hint = " (the whole cycle is the arm cell now: kind: arm)" if self.kind == "cycle" else ""
            raise ValueError(f"kind: unknown trial kind {self.kind!r}{hint}; known kinds: {', '.join(TRIALS)}")
        model = TRIALS[self.kind].config
        if "seed" in model.model_fields and "seed" in self.trial:
            raise ValueError("trial.seed: each trial's seed is the campaign's `seed` + the trial index; "
                             "set the campaign's `seed` instead")
        try:
            parsed = model.model_validate(self.trial)
        except ValidationError as e:
            lines = [f"trial.{'.'.join(str(p) for p in err['loc'])}: {err['msg']} (got {err.get('input')!r})"
                     for err in e.errors()]
            raise ValueError("; ".join(lines)) from None
        # Store the effective trial config (defaults filled in): campaign.yaml then records
        # exactly what ran, and a resume compares like with like.
        effective = parsed.model_dump(mode="json", exclude={"seed"})
        if effective != self.trial:
            object.__setattr__(self, "trial", effective)
        return self

    def trial_config(self, seed: int) -> BaseModel:
        """The kind's config model for one trial (its ``seed`` field, when it has one, set)."""
        from peghole.campaign.trials import TRIALS

        model = TRIALS[self.kind].config
        data = dict(self.trial)
        if "seed" in model.model_fields:
            data["seed"] = seed
        return model.model_validate(data)

    def trial_seed(self, index: int) -> int:
        return self.seed + index

    def identity(self) -> dict[str, Any]:
        """What a resumed campaign must share with the stored one: everything that changes a
        trial's result. ``trials`` (extend a campaign) and the timeout may differ."""
        return self.model_dump(mode="json", exclude={"trials", "trial_timeout_s"})
