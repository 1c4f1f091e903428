"""fivebar_packing: the packing cell of a hybrid-drive five-bar linkage."""

__version__ = '0.1.0'
