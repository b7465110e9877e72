"""MIT-mode impedance actuators (the protocol of the MIT Cheetah motor controller, used by
many low-cost CAN arm motors): codec, master protocol and a virtual actuator."""
