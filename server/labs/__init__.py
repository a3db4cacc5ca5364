"""The code labs: the registry of ``labs/<id>/``, the grading driver and the result model."""
from server.labs.driver import grade
from server.labs.models import LabResult, TestResult
from server.labs.registry import Lab, Registry, registry

__all__ = ["Lab", "LabResult", "Registry", "TestResult", "grade", "registry"]
