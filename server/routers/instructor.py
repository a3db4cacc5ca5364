"""Instructor endpoints (the instructor token). The class-server work adds the roster,
dashboard, gradebook and regrade here."""
from fastapi import APIRouter, Depends, HTTPException, Request

from ..auth import require_instructor

router = APIRouter(prefix="/api/instructor", tags=["instructor"],
                   dependencies=[Depends(require_instructor)])


@router.get("/join-code")
def get_join_code(request: Request) -> dict:
    """The code students give to register while the server runs with --class-mode."""
    code = request.app.state.join_code
    if code is None:
        raise HTTPException(404, "This server is in self-study mode (anyone may register); "
                                 "start it with --class-mode to use a join code.")
    return {"join_code": code, "join_link": f"/?join={code}"}
