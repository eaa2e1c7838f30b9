"""The measurement campaign: plan interpretation, the engine, crash-safe MCAP session folders."""
