from glob import glob

from setuptools import setup

package_name = "lamp_nav2"

setup(
    name=package_name,
    version="0.2.0",
    packages=[package_name],
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{package_name}"]),
        (f"share/{package_name}", ["package.xml", "README.md"]),
        (f"share/{package_name}/launch", glob("launch/*.launch.py")),
        (f"share/{package_name}/config", glob("config/*.yaml")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="LAMP maintainers",
    maintainer_email="lamp@example.com",
    description="Language goals to Nav2, floor by floor, through a LAMP service",
    license="Apache-2.0",
    extras_require={"test": ["pytest"]},
    entry_points={"console_scripts": [f"lamp_nav2 = {package_name}.node:main"]},
)
