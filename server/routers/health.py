from fastapi import APIRouter, Request

router = APIRouter(tags=["health"])


@router.get("/healthz")
def healthz(request: Request) -> dict:
    """Liveness plus what a host wants to know: grader and model-cache status."""
    state = request.app.state
    grader = getattr(state, "grader", None)
    grader_status = grader.status() if grader is not None else {
        "available": False, "reason": getattr(state, "grader_error", "the grader is not installed")}
    return {
        "status": "ok",
        "grader": grader_status,
        "models": state.runtime.status(),
        "sessions": len(state.live_sessions),
    }
