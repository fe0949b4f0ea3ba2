"""Tasks, headless simulators, scripted experts and demo generation (no torch needed)."""
