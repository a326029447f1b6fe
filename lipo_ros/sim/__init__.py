"""Test doubles of the controllers lipo_ros feeds (pure logic in jtc.py, node in jtc_node.py)."""
