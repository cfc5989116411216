"""ament_python package `oebevseg_ros`: the OE-BevSeg model, adapters, bag tools and node."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "oebevseg_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=["oebevseg_core*", "msg_adapters*", "live_runtime*", "bags*",
                                    "oebevseg_ros*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml") + glob("config/*.xml")),
        (f"share/{PACKAGE}/models", ["models/demo_cl.pt"]),
        (f"share/{PACKAGE}/launch", glob("launch/*.py")),
        (f"share/{PACKAGE}/schema", glob("schema/*.json")),
    ],
    # C++ sources, built on the target machine
    package_data={"oebevseg_core.ops": ["kernels/*.cpp", "kernels/*.h"]},
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="OE-BevSeg ROS 2 maintainers",
    maintainer_email="oebevseg@example.org",
    description="OE-BevSeg BEV vehicle segmentation for ROS 2 Jazzy",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "oebevseg = oebevseg_ros.cli:main",
            "bev_node = oebevseg_ros.bev_node:main",
            "bev_managed_node = oebevseg_ros.managed_node:main",
        ],
    },
)
