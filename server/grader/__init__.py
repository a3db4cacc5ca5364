"""Sandboxed grading of student code: a zygote forks one confined child per submission.

    grader = Grader(limits=Limits(), dev_mode=False)
    grader.start()
    with grader.session(code) as child:
        value = child.call("aggregate", D_obs, D_act, new_obs, new_act)
"""

from .limits import Limits
from .sandbox import Elapsed, Grader, SandboxUnavailable, Session, StudentCodeError

__all__ = ["Elapsed", "Grader", "Limits", "SandboxUnavailable", "Session", "StudentCodeError"]
