"""The memory-lean autograd nodes of MVDNet's efficient path (``efficient=True``).

Each 3D layer group is its own ``torch.autograd.Function`` that keeps only its inputs and
recomputes the rest in backward, a few depth planes at a time (``chunked``): the stem and the
sweep (``stem``, ``sweep``), the residual chain and cost head (``layers``), and the convolutions
split by plane or coordinate (``split_conv``). Same function, far less memory (DESIGN.md §5).
"""
