"""Helpers shared by the route modules: job row -> public model, request -> pipeline options."""

from __future__ import annotations

from typing import TYPE_CHECKING

from server.api.solver_params import check_solver_params
from server.errors import ApiError
from server.job import Job
from server.models import ArtifactPublic, InspectionAccepted, InspectionPublic, InspectionSummary, Links, Timings

if TYPE_CHECKING:
    from server.app import Daemon

__all__ = ["links", "public", "summary", "accepted", "build_options", "body_digest", "check_recipes", "get_job"]




def links(job_id: str) -> Links:
    return Links(self=f"/v1/inspections/{job_id}", artifacts=f"/v1/inspections/{job_id}/artifacts")


def summary(job: Job, artifact_count: int | None = None) -> InspectionSummary:
    """The list item of ``job`` (no options, no artifact list); ``artifact_count`` defaults to the job's own."""
    fields = _summary_fields(job)
    if artifact_count is not None:
        fields["artifact_count"] = artifact_count
    return InspectionSummary(**fields)


def public(job: Job) -> InspectionPublic:
    base = f"/v1/inspections/{job.id}/artifacts/"
    return InspectionPublic(
        **_summary_fields(job), metrics=job.metrics or {}, options=job.options or {},
        artifacts=[ArtifactPublic(name=a.name, media_type=a.media_type, bytes=a.bytes, href=base + a.name)
                   for a in job.artifacts],
    )


def _summary_fields(job: Job) -> dict:
    return dict(id=job.id, kind=job.kind, part_id=job.part_id, profile=job.profile, state=job.state,
                error=job.error, created_at=job.created_at, timings=Timings(**job.timings()), verdict=job.verdict,
                artifact_count=len(job.artifacts), links=links(job.id))


def accepted(job: Job) -> InspectionAccepted:
    return InspectionAccepted(id=job.id, state=job.state, links=links(job.id))


def get_job(daemon: "Daemon", job_id: str) -> Job:
    """The job, or a 404."""
    job = daemon.store.get(job_id)
    if job is None:
        raise ApiError(404, "not_found", f"no inspection {job_id!r}")
    return job


def body_digest(body) -> str:
    """SHA-256 (hex) of a request body's fields, the idempotency hash: the same key with another body
    is a conflict. ``params`` stays the client's dict (validated by the solvers' contracts, not the
    schema), so the serializer is told not to warn about it."""
    import hashlib
    import json

    return hashlib.sha256(json.dumps(body.model_dump(warnings=False), sort_keys=True).encode()).hexdigest()


def build_options(daemon: "Daemon", body, *, station_only: bool, frames: int) -> tuple[str, dict]:
    """Pipeline options from a request, its recipe and a profile's ``[processing]``.

    Parameters
    ----------
    body : InspectionCreate or AnalysisParams
        Its ``recipe`` (inspections) names one of the profile's ``[recipes.NAME]``: the recipe's
        ``methods``, ``foil`` and ``params`` replace ``[processing]``'s, and the body's own
        ``methods``, ``foil`` and ``params`` replace the recipe's.
    station_only : bool
        The request must use the station's own profile (hardware captures).
    frames : int
        Frames of the stack to be solved (bounds ``min_observations``).

    Returns
    -------
    profile_name, options : str, dict
        ``options`` are validated keyword arguments of ``algorithms.pipeline.Options``
        (solver parameter values by :func:`server.api.solver_params.check_solver_params`), plus
        ``recipe`` (the recipe's name, or ``None``) for the job runner's verdict
        (``Job.pipeline_options`` leaves it out for the pipeline).

    Raises
    ------
    ApiError
        422 for an unknown or foreign profile or invalid options; 422 ``unknown_recipe`` naming a recipe
        the profile does not list (and the ones it does).
    """
    from algorithms.pipeline import Options

    profile = daemon.profile
    if body.profile is not None and body.profile != profile.name:
        if station_only:
            raise ApiError(422, "invalid_request",
                           f"this station runs profile {profile.name!r}; it cannot capture with {body.profile!r}")
        from server.profiles import ProfileError, list_profiles, load_profile

        if body.profile not in list_profiles():  # a name, never a path on the station host
            raise ApiError(422, "invalid_request",
                           f"no profile named {body.profile!r}; shipped: {', '.join(list_profiles())}")
        try:
            profile = load_profile(body.profile)
        except ProfileError as exc:
            raise ApiError(422, "invalid_request", f"profile: {exc.reason}") from None
    name = getattr(body, "recipe", None) or None
    try:
        recipe = profile.recipe(name)
    except KeyError as exc:
        raise ApiError(422, "unknown_recipe", f"recipe: {exc.args[0]}") from None
    proc = profile.processing
    opts = {
        "methods": list(_first(proc.methods, body.methods, recipe and recipe.methods)),
        "foil": _first(proc.foil, body.foil, recipe and recipe.foil),
        "foil_method": proc.foil_method,
        "depth": proc.depth if getattr(body, "depth", None) is None else body.depth,
        "gif": getattr(body, "gif", True),
        "outputs": body.outputs,
        "params": body.params or (recipe.params if recipe is not None else None) or {},
    }
    try:
        opts["params"] = check_solver_params(opts["params"], frames=frames)  # first: reasons name params.<m>.<name>
        Options(**opts)
    except (ValueError, TypeError) as exc:
        raise ApiError(422, "invalid_request", str(exc)) from None
    opts["recipe"] = name
    return profile.name, opts


def _first(default, *values):
    """The first of ``values`` that is not ``None``, else ``default``."""
    return next((v for v in values if v is not None), default)


def check_recipes(daemon: "Daemon") -> None:
    """Check every ``[recipes.NAME]`` of the daemon's profile as a request naming it would be checked
    (solver names and parameter contracts), at start-up.

    Raises
    ------
    server.profiles.ProfileError
        A recipe a request could not use, naming ``recipes.NAME`` and why.
    """
    from server.models import InspectionCreate
    from server.profiles import ProfileError

    for name in daemon.profile.recipes:
        try:
            build_options(daemon, InspectionCreate(part_id="check", recipe=name), station_only=True,
                          frames=daemon.profile.k)
        except ApiError as exc:
            raise ProfileError(f"recipes.{name}: {exc.detail}", daemon.profile.source) from None
