"""From a camera to a robot: depth images to the cloud a policy was trained on (:mod:`equiform.serve.camera`)."""
