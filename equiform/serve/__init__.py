"""From a camera to a robot: depth images to the cloud a policy was trained on
(:mod:`equiform.serve.camera`), the policy server of ``equiform serve`` (:mod:`equiform.serve.server`,
wire format :mod:`equiform.serve.protocol`) and the robot-side client (:mod:`equiform.serve.client`).
The server and client need the ``serve`` extra (websockets, msgpack); the camera helper does not."""
