from setuptools import find_packages, setup

package_name = "hirobot_high"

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
    description="High-level policy of Hi Robot: a small VLM that turns prompts, images and interjections into atomic commands and utterances.",
    license="Apache-2.0",
    entry_points={"console_scripts": ["high_level = hirobot_high.node:main"]},
)
