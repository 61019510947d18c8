"""Pure perception: numpy frames in, grasp / plucking targets out.

No I/O, no threads, no vendor SDK, no Zenoh. Each stage is a plain function or a
small class, and :class:`pipeline.core.Pipeline` times every stage.
"""
