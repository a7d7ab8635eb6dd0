"""The ground station's I/O edges: the MAVLink GCS client and the Zenoh mocap subscriber."""
