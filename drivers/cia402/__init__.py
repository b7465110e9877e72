"""CANopen CiA 402 drives in cyclic synchronous position mode: object dictionary, master
protocol (on the canopen library) and a virtual drive implementing the device side."""
