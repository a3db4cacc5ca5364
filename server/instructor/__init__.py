"""The instructor's side of the class server: roster import, class progress, item analysis,
gradebook and regrade (SPEC §4, §8). The router in ``server/routers/instructor.py`` is thin."""
