"""Input: every file and option value a command reads, parsed and refused the same way by every command.

numbers (the one number parser), vectors (CLI 'x,y,z' options), text_files, tables (delimited tables),
campaign_csv, sixdof (6-DOF CSVs, column mappings, presets/), plate, world_poses, measurements (any
measurement file → PoseSet), output_paths (where an output may be written).
"""
