"""The fused compiled tick (app.control.fused._kernels)."""
