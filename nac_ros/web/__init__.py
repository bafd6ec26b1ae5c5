"""The cockpit's static page (index.html, cockpit.js, cockpit.css), served by nac_ros/nodes/cockpit_node.py.

Plain files, no build step and nothing fetched from elsewhere: the page works on a machine without
network access. This package holds no code; it exists so that setup.py's package_data installs the
files next to the nodes (cockpit_node finds them by path, see ``nac_ros/nodes/cockpit/files.py static_dir``).
"""
