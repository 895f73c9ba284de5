"""render_farm: planning, executors, ledger and service for large synth jobs (to come)."""
