"""Dashboard pages of the training jobs: the list with live progress (``/dashboard/api/jobs``);
admin: cancel a job, queue a new one from an uploaded dataset."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Form, Request, UploadFile
from fastapi.responses import HTMLResponse, Response
from starlette.concurrency import run_in_threadpool

from app.core.db import commit
from app.core.deps import SessionDep, StateDep
from app.core.errors import ServiceError
from app.dashboard.web import (
    AdminDep,
    BrowserDep,
    CsrfField,
    SignerDep,
    UserDep,
    redirect,
    render,
    require_csrf,
)
from app.datasets import service as datasets
from app.jobs import service as jobs
from app.jobs.models import JobStatus
from app.jobs.schemas import HyperParameters, TrainingJobCreate, validate_hyperparameters

__all__ = ["router"]

router = APIRouter(include_in_schema=False)


# --- training jobs ------------------------------------------------------------------------


def _job_json(job: Any) -> dict[str, Any]:
    progress = job.progress or {}
    return {
        "id": job.id,
        "status": job.status,
        "kind": job.kind,  # train, or optimize (a trajectory optimisation: no epochs, no loss)
        "model_kind": job.model_kind,
        "dataset_id": job.dataset_id,
        "created_at": job.created_at.isoformat(),
        "created_by": job.created_by,
        "cancel_requested": job.cancel_requested,
        "epoch": progress.get("epoch"),
        "epochs": progress.get("epochs"),
        "loss": progress.get("loss") or {},
        "validation": progress.get("validation") or {},
        # The per-epoch history (the loss curve), for running jobs only: the curve draws
        # running jobs, and the list refreshes every 2 s.
        "history": (progress.get("history") or [])
        if job.status == JobStatus.RUNNING.value and job.kind == "train"
        else [],
        "error": job.error,
        "result": (
            f"{job.result_model_name}:{job.result_model_version}" if job.result_model_name else None
        ),
        "final": JobStatus(job.status).is_final,
    }


@router.get("/dashboard/jobs", response_class=HTMLResponse)
def jobs_page(
    request: Request,
    session: SessionDep,
    state: StateDep,
    browser: BrowserDep,
    signer: SignerDep,
    _user: UserDep,
) -> HTMLResponse:
    page = jobs.list_jobs(session=session, limit=100)
    return render(
        request,
        "jobs.html",
        browser=browser,
        signer=signer,
        state=state,
        jobs=[_job_json(j) for j in page.items],
        total=page.total,
        datasets=datasets.list_datasets(session=session, limit=100).items,
    )


@router.get("/dashboard/api/jobs")
def jobs_json(session: SessionDep, _user: UserDep) -> dict[str, Any]:
    page = jobs.list_jobs(session=session, limit=100)
    return {"items": [_job_json(j) for j in page.items], "total": page.total}


@router.post("/dashboard/jobs/{job_id}/cancel")
def cancel_job(
    job_id: str,
    session: SessionDep,
    browser: BrowserDep,
    signer: SignerDep,
    _admin: AdminDep,
    csrf_token: CsrfField = None,
) -> Response:
    require_csrf(signer, browser, csrf_token)
    try:
        outcome = jobs.cancel_job(session=session, job_id=job_id)
        commit(session)
    except ServiceError as exc:
        return redirect("/dashboard/jobs", error=exc.detail)
    said = "cancelled" if outcome.immediate else "asked to stop at its next batch"
    return redirect("/dashboard/jobs", flash=f"job {job_id} {said}")


@router.post("/dashboard/jobs/new")
async def new_job(
    session: SessionDep,
    state: StateDep,
    browser: BrowserDep,
    signer: SignerDep,
    admin: AdminDep,
    file: UploadFile,
    model_kind: Annotated[str, Form()] = "hpinn",
    epochs: Annotated[int, Form(ge=1)] = 20,
    model_name: Annotated[str, Form()] = "",
    promote_to: Annotated[str, Form()] = "",
    metadata: Annotated[str, Form()] = "",
    csrf_token: CsrfField = None,
) -> Response:
    require_csrf(signer, browser, csrf_token)

    def store_and_submit() -> str:
        outcome = datasets.store_dataset(
            session=session,
            data_dir=state.settings.data_dir,
            max_bytes=state.settings.max_upload_bytes,
            file=datasets.UploadPart(file.filename or "upload", file.file),
            metadata=metadata or None,
            created_by=admin.name,
        )
        request_body = TrainingJobCreate(
            dataset_id=outcome.dataset.id,
            model_kind=model_kind,  # type: ignore[arg-type]
            hyperparameters=HyperParameters(epochs=epochs),
            model_name=model_name or None,
            promote_to=promote_to or None,
        )
        job = jobs.submit_job(
            session=session,
            dataset_id=outcome.dataset.id,
            model_kind=request_body.model_kind,
            hyperparameters=validate_hyperparameters(request_body),
            model_name=request_body.model_name,
            promote_to=request_body.promote_to,
            created_by=admin.name,
        )
        commit(session)
        return job.id

    try:
        job_id = await run_in_threadpool(store_and_submit)
    except (ServiceError, ValueError) as exc:
        detail = exc.detail if isinstance(exc, ServiceError) else str(exc)
        return redirect("/dashboard/jobs", error=detail)
    return redirect("/dashboard/jobs", flash=f"queued job {job_id}")
