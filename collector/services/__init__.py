"""The commands' work as plain functions (offline engine, devices, studies, demo, validation): no typer."""
