"""Reading and checking what users give: measurement files, plates, world poses, CLI vectors."""
