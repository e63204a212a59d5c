"""Running the definitions: the r3 command, in-process materialization, backfills."""
