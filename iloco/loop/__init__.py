"""Loop closing: place recognition (a bag of binary words; density images of the depth for
sessions without colour), verification, and the loop closer that runs beside tracking."""
