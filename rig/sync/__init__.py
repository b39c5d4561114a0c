"""Hardware sync: the trigger box (driver, emulator), device clock models, sync sets, the sync monitor."""
