"""Policy files: the safetensors bundle (read, validate, write), the network and its action
heads, and imports of networks trained elsewhere."""
