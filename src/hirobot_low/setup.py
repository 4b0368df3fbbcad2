from setuptools import find_packages, setup

package_name = "hirobot_low"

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
    description="Low-level policy of Hi Robot: a pi0-style flow-matching VLA that turns images, a command and the joint state into action chunks.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "low_level = hirobot_low.node:main",
        ],
    },
)
