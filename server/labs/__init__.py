"""The code labs: the registry of ``labs/<id>/``, the grading driver and the result model."""
from server.labs.driver import MAX_CODE_BYTES, grade
from server.labs.models import LabResult, TestResult
from server.labs.registry import Lab, Registry, registry

__all__ = ["MAX_CODE_BYTES", "Lab", "LabResult", "Registry", "TestResult", "grade", "registry"]
