"""CAN side of the cell: the CiA 402 bridge and the simulated drives (python-can, canopen)."""
