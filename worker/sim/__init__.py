"""Ground-truth simulation: scenarios, a camera renderer and the bundles it writes."""
