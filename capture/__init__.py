"""The take format: writer, reader, sync sets, recovery, verify, import/export. Never imports ``rig``."""
