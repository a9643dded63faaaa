"""Template banks and matching: the bank format, the masked-descriptor index and its cascade, the compiled kernels, the 8-bit coarse stage, the first stage across objects, mapped rows."""
