"""Serving a policy over websockets (the ``faster-vla[serve]`` extra): the wire format
(:mod:`~faster.serving.protocol`, openpi's, extended for streaming), the server
(:mod:`~faster.serving.server`, ``faster serve``), its clients (:mod:`~faster.serving.ws_client`:
``PolicyClient`` and the robot's ``WebsocketBackend``) and a load test
(:mod:`~faster.serving.loadtest`)."""
