from setuptools import find_packages, setup

package_name = "hirobot_common"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="hirobot developers",
    maintainer_email="dev@hirobot.invalid",
    description="Shared runtime of the hirobot nodes and the rosbag2-compatible MCAP bag format.",
    license="Apache-2.0",
)
