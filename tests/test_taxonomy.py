from funcbin.labels import taxonomy


def test_rod_categories_refine_action_and_assist_by_end():
    names = [c["name"] for c in taxonomy.categories("connecting_rod")]
    assert names == [
        "grasping",
        "action_big_end",
        "action_small_end",
        "action_assist_big_end",
        "action_assist_small_end",
    ]
    assert [c["id"] for c in taxonomy.categories("connecting_rod")] == [1, 2, 3, 4, 5]
    assert taxonomy.num_classes("connecting_rod") == 6


def test_bolt_has_no_action_assist_category():
    cats = taxonomy.categories("bolt")
    assert [c["name"] for c in cats] == ["grasping", "action"]
    assert all(c["function"] != "action_assist" for c in cats)


def test_category_id_ignores_region_class_for_unrefined_function():
    assert taxonomy.category_id("bolt", "action", "whatever") == 2
    assert taxonomy.category_id("connecting_rod", "action_assist", "small_end") == 5


def test_palette_is_the_papers_fig3_colours():
    assert taxonomy.BY_NAME["grasping"].color == (0, 0, 255)
    assert taxonomy.BY_NAME["action"].color == (255, 0, 0)
    assert taxonomy.BY_NAME["action_assist"].color == (255, 255, 0)
