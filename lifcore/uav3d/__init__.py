"""The UAV3D dataset format: its layout, records, camera rig and reader (the writer is sim_link's)."""
