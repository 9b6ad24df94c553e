#!/usr/bin/env bash
# The photo-pair generator's larger photograph set (issue 34): real single photographs from Debian's
# wallpaper packages, copied into DEST (default runs/photos, not committed) for
# `stereorisk train --recipe photo-finetune --set photo_dir=DEST`. Tests and CI use scikit-image's
# photographs alone and never need this.
#
# Only photographs: the packages' drawings, renders and abstract art are left out (the list below
# was chosen by looking at every image), and none is a view of a stereo or multi-view dataset.
# Licences (Debian's copyright files, copied to DEST/licences/): mate-backgrounds GPL-2+,
# lomiri-wallpapers CC-BY-4.0 / CC-BY-SA-4.0 / CC0-1.0 per file, plasma-workspace-wallpapers
# GPL-2+ (each wallpaper's metadata.json names its author and CC-BY-SA-4.0 licence, copied too).
# docs/photopairs.md lists the sets.
set -euo pipefail
DEST=$(realpath -m "${1:-runs/photos}")
PACKAGES="mate-backgrounds lomiri-wallpapers-16.04 lomiri-wallpapers-20.04 plasma-workspace-wallpapers"
MATE="Garden Dune Wood Aqua TwoWings Storm GreenMeadow RainDrops Blinds FreshFlower LadyBird YellowFlower"
LOMIRI="aitzgorri_by_Aitzol_Berasategi Bridge_by_Sander_Klootwijk Dragonfly_by_Bolly friends_by_Aitzol_Berasategi
greentock_by_Peter_Nerlich life_by_Aitzol_Berasategi picosdeeuropa_by_Aitzol_Berasategi Picture_0B_by_freespace
Picture_1A_by_freespace seeding_by_Clements_Engelhardt sunset_by_Aitzol_Berasategi Wine_by_Jakkub_Mede
analogpattern_by_Peter_Nerlich free_by_Peter_Nerlich Kleiber_by_Lukas_Baubkus"
PLASMA="BytheWater ColdRipple ColorfulCups EveningGlow FallenLeaf Grey OneStandsOut Path summer_1am"

if [ -d "$DEST" ] && [ -n "$(ls -A "$DEST" 2>/dev/null)" ]; then
    echo "error: $DEST exists and is not empty; remove it or name another folder" >&2
    exit 1
fi
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
cd "$tmp"
# apt needs its package lists once on a new machine
ls /var/lib/apt/lists/*Packages* >/dev/null 2>&1 || apt-get update -qq
apt-get download -qq $PACKAGES 2>/dev/null || apt-get download $PACKAGES
for deb in *.deb; do dpkg-deb -x "$deb" x; done
mkdir -p "$DEST/licences"
n=0
for name in $MATE; do
    cp "x/usr/share/backgrounds/mate/nature/$name.jpg" "$DEST/mate-$name.jpg"; n=$((n + 1))
done
for name in $LOMIRI; do
    cp "$(find x/usr/share/backgrounds -name "$name.jpg" | head -1)" "$DEST/lomiri-$name.jpg"; n=$((n + 1))
done
for name in $PLASMA; do
    dir=x/usr/share/wallpapers/$name
    img=$dir/contents/images/1920x1080.jpg
    [ -f "$img" ] || img=$(ls -S "$dir"/contents/images/* | head -1)
    cp "$img" "$DEST/plasma-$name.jpg"; n=$((n + 1))
    [ -f "$dir/metadata.json" ] && cp "$dir/metadata.json" "$DEST/licences/plasma-$name.metadata.json"
done
for pkg in $PACKAGES; do
    cp "x/usr/share/doc/$pkg/copyright" "$DEST/licences/$pkg.copyright"
done
echo "installed $n photographs in $DEST"
