"""One APIRouter per noun; ``server/app.py`` wires them together."""
