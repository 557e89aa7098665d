"""Flying and scoring: flights and their metrics, the trained policy's test flights, the
paper's experiments, the engine table, the centralised LLM baseline, diagnostics and figures."""
