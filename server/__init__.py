"""The lecture server: FastAPI wiring, storage, the sim session runner and the grader."""
