"""The rig daemon: one supervised worker process per camera, an HTTP/JSON API, an event stream."""
