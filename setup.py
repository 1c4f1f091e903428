"""ament_python build script for fivebar_packing."""

from glob import glob

from setuptools import find_packages, setup

package_name = 'fivebar_packing'
# The one version string; package.xml carries the same (test_package_layout checks it).
version = '0.1.0'

setup(
    name=package_name,
    version=version,
    packages=find_packages(exclude=['test', 'test.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', sorted(glob('config/*'))),
        ('share/' + package_name + '/launch', sorted(glob('launch/*.launch.py'))),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='fivebar_packing maintainers',
    maintainer_email='fivebar-packing@example.com',
    description='Five-bar packing cell: NSGA-II + GRA-C synthesis, crank profiles and servo streaming.',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'fivebar-synth = fivebar_packing.cli.synth:main',
            'synthesis_node = fivebar_packing.nodes.synthesis_node:main',
            'trajectory_node = fivebar_packing.nodes.trajectory_node:main',
            'can_bridge_node = fivebar_packing.nodes.can_bridge_node:main',
            'packing_cell = fivebar_packing.cli.cell:main',
            'fivebar-monitor = fivebar_packing.cli.monitor:main',
        ],
    },
)
