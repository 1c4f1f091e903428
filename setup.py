"""ament_python build script for fivebar_packing, with the native motor-rate core (pybind11)."""

import os
from glob import glob

from pybind11.setup_helpers import ParallelCompile, Pybind11Extension, build_ext
from setuptools import find_packages, setup

package_name = 'fivebar_packing'
# The one version string; package.xml carries the same (test_package_layout checks it).
version = '0.1.0'
native = os.path.join(package_name, 'native')


def _needs_recompile(obj: str, src: str) -> bool:
    """An object is stale when its source or any header of the core is newer (pybind11's naive
    check looks at the source alone)."""
    if not os.path.exists(obj):
        return True
    newest = max(os.path.getmtime(p) for p in [src, *glob(os.path.join(native, '*.hpp'))])
    return newest > os.path.getmtime(obj)


ParallelCompile('FIVEBAR_BUILD_JOBS', default=2, needs_recompile=_needs_recompile).install()

# FIVEBAR_SANITIZE=1 (scripts/sanitize) builds the core with AddressSanitizer and UBSan.
sanitize = ['-fsanitize=address,undefined', '-fno-omit-frame-pointer'] if os.environ.get('FIVEBAR_SANITIZE') else []
motor_core = Pybind11Extension(
    f'{package_name}._motor_core',
    sorted(glob(os.path.join(native, '*.cpp'))),
    cxx_std=17,
    extra_compile_args=['-O2', '-Wall', '-Wextra', *sanitize],
    extra_link_args=['-pthread', *sanitize],
    libraries=['dl'],  # dlopen: the setpoint stream finds rcl in the process (native/stream.cpp)
)

setup(
    name=package_name,
    version=version,
    packages=find_packages(exclude=['test', 'test.*']),
    # the operator page's static files, uPlot among them (vendored from npm, MIT)
    package_data={'fivebar_packing.web': ['static/*.html', 'static/*.js', 'static/*.css', 'static/vendor/*']},
    ext_modules=[motor_core],
    cmdclass={'build_ext': build_ext},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', sorted(glob('config/*'))),
        ('share/' + package_name + '/launch', sorted(glob('launch/*.launch.py'))),
    ],
    install_requires=['setuptools'],
    zip_safe=False,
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
            'fivebar-record = fivebar_packing.cli.record:main',
            'fivebar-web = fivebar_packing.cli.web:main',
        ],
    },
)
