"""The study's HTTP interface: external simulators (digital twins) train against, and are served
by, the agents over JSON (``docs/bridge.md``).

* :mod:`~gantry_sb3.bridge.schema`: the request and answer bodies (pydantic, so the OpenAPI
  document at ``/docs`` is the contract);
* :mod:`~gantry_sb3.bridge.app`: the FastAPI app over an
  :class:`~gantry_sb3.sim.external.ExternalLink`;
* :mod:`~gantry_sb3.bridge.server`: ``--listen`` parsing, the bind policy, uvicorn in a thread;
* :mod:`~gantry_sb3.bridge.serve`: trained models answering the twin's queries;
* :mod:`~gantry_sb3.bridge.client`: the built-in line as a client (tests, benchmark), over
  :mod:`~gantry_sb3.bridge.wire`, a small keep-alive HTTP/1.1 client.

The server needs the ``[bridge]`` extra (FastAPI, uvicorn); the clients need no HTTP
package.
"""
